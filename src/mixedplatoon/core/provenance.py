"""Atomic writes and per-stage manifests.

Every stage writes its outputs through :func:`atomic_outputs`, so a stage that fails leaves
nothing half-written, and finishes with :func:`write_manifest`, which records the sha256 of each
input and output, the parameters, the package version, the git commit and the versions of the
numerical libraries. ``python -m mixedplatoon.core.provenance verify results`` checks that every
file still matches its manifest, and that every output the DAG expects (``results/outputs.json``,
written by the workflow's ``list_expected_outputs`` rule) exists and is recorded by a manifest.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as _dt
import hashlib
import json
import os
import subprocess
import sys
import tempfile
from collections.abc import Iterable, Iterator, Mapping
from importlib import metadata
from pathlib import Path

from mixedplatoon import __version__
from mixedplatoon.core.layout import CHECKS, EXPECTED_OUTPUTS, MANIFEST, SUMMARY

TRACKED_LIBRARIES = ("numpy", "scipy", "torch", "gpytorch", "casadi", "control", "pandas")
MANIFEST_NAME = MANIFEST
#: The DAG's expected outputs, one list per results folder (rule ``list_expected_outputs``).
EXPECTED_OUTPUTS_NAME = EXPECTED_OUTPUTS
#: Expected outputs no stage manifest records: the manifests, Snakemake's logs and benchmarks, the
#: checks and the summary (both rebuilt from the manifested results), the list itself.
UNMANIFESTED = (MANIFEST_NAME, "logs", "benchmarks", CHECKS, SUMMARY, EXPECTED_OUTPUTS_NAME)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def sha256_of(path: str | os.PathLike) -> str:
    """Hex sha256 of a file, read in 1 MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


@contextlib.contextmanager
def atomic_outputs(*paths: str | os.PathLike) -> Iterator[list[Path]]:
    """Yield temporary paths beside ``paths``; move them into place only if the block succeeds.

    On any exception the temporary files are removed and the final paths are left untouched,
    so a failed stage never leaves a partial artifact behind.
    """
    finals = [Path(p) for p in paths]
    mask = _umask()
    temps = []
    for final in finals:
        final.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{final.name}.", suffix=final.suffix, dir=final.parent)
        os.close(fd)
        os.chmod(tmp, 0o666 & ~mask)  # mkstemp makes 0600; artifacts follow the umask
        temps.append(Path(tmp))
    try:
        yield temps
    except BaseException:
        for tmp in temps:
            tmp.unlink(missing_ok=True)
        raise
    for tmp, final in zip(temps, finals):
        os.replace(tmp, final)


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    with atomic_outputs(path) as (tmp,):
        tmp.write_text(text)


def write_json_atomic(path: str | os.PathLike, obj: object) -> None:
    """Write ``obj`` as indented JSON to ``path`` atomically."""
    write_text_atomic(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


def library_versions() -> dict[str, str]:
    """Installed versions of the numerical libraries (read from metadata, nothing is imported)."""
    versions = {"python": sys.version.split()[0]}
    for name in TRACKED_LIBRARIES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def git_commit(cwd: str | os.PathLike = ".") -> str:
    """Current commit of the working tree, ``+dirty`` when it has uncommitted changes."""
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=cwd, capture_output=True, text=True, check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return commit + ("+dirty" if dirty else "")


def write_manifest(
    stage_dir: str | os.PathLike,
    stage: str,
    inputs: Iterable[str | os.PathLike],
    outputs: Iterable[str | os.PathLike],
    params: Mapping[str, object],
    speed_index: Mapping[str, object] | None = None,
) -> Path:
    """Record the inputs, outputs, parameters and software of one stage run.

    One job writes one stage folder's manifest (a stage that runs as several jobs gets its
    manifest from the job that collects them), so manifests are never written concurrently.
    A timed job also records the machine-speed index it measured
    (:func:`mixedplatoon.core.speed_index.measure`), which the summary's timing section prints.
    """
    path = Path(stage_dir) / MANIFEST_NAME
    manifest = {
        "stage": stage,
        "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "package_version": __version__,
        "git_commit": git_commit(),
        "versions": library_versions(),
        "params": dict(params),
        "inputs": {str(p): sha256_of(p) for p in inputs},
        "outputs": {str(p): sha256_of(p) for p in outputs},
    }
    if speed_index is not None:
        manifest["speed_index"] = dict(speed_index)
    write_json_atomic(path, manifest)
    return path


def verify_manifests(root: str | os.PathLike) -> list[str]:
    """Check every manifest under ``root``: each output and each input it lists must exist
    with the sha256 it recorded. A missing input (a deleted Monte Carlo batch folder, say) or
    an altered one means the stage's outputs no longer follow from what is on disk. Returns
    one line per problem."""
    problems = []
    manifests = sorted(Path(root).rglob(MANIFEST_NAME))
    if not manifests:
        problems.append(f"no {MANIFEST_NAME} found under {root}")
    for manifest_path in manifests:
        try:
            manifest = json.loads(manifest_path.read_text())
        except ValueError as err:
            problems.append(f"{manifest_path}: not valid JSON ({err})")
            continue
        for kind, what in (("outputs", "output"), ("inputs", "input")):
            for path, expected in manifest.get(kind, {}).items():
                if not Path(path).exists():
                    problems.append(f"{manifest_path}: {what} {path} is missing")
                elif (actual := sha256_of(path)) != expected:
                    problems.append(
                        f"{manifest_path}: {what} {path} has sha256 {actual[:12]}..., the "
                        f"manifest recorded {expected[:12]}... (file altered after the stage "
                        "ran)")
    return problems


def write_expected_outputs(path: str | os.PathLike, outputs: Iterable[str]) -> None:
    """Record the DAG's expected outputs (what ``snakemake`` would build) at ``path``."""
    write_json_atomic(path, {"outputs": sorted({str(output) for output in outputs})})


def verify_expected_outputs(roots: Iterable[str | os.PathLike]) -> list[str]:
    """Check every expected-outputs list under ``roots``: each listed file must exist and,
    outside :data:`UNMANIFESTED`, be an output of some manifest under ``roots``, so a deleted
    result (a Monte Carlo batch folder, say) or a stage without its manifest is found even
    though no remaining manifest mentions it. Returns one line per problem."""
    roots = [Path(root) for root in roots]
    lists = sorted(path for root in roots for path in root.rglob(EXPECTED_OUTPUTS_NAME))
    if not lists:
        return [f"no {EXPECTED_OUTPUTS_NAME} under {', '.join(map(str, roots))}: the DAG's "
                "expected outputs are unknown (run snakemake)"]
    recorded = set()
    for manifest_path in (path for root in roots for path in root.rglob(MANIFEST_NAME)):
        with contextlib.suppress(ValueError, OSError):
            recorded.update(json.loads(manifest_path.read_text()).get("outputs", {}))
    problems = []
    for list_path in lists:
        try:
            outputs = json.loads(list_path.read_text())["outputs"]
        except (ValueError, KeyError, TypeError) as err:
            problems.append(f"{list_path}: expected a JSON object with a list 'outputs' ({err})")
            continue
        for output in outputs:
            if not Path(output).exists():
                problems.append(f"{list_path}: expected output {output} is missing "
                                "(snakemake rebuilds it)")
            elif output not in recorded and not set(Path(output).parts) & set(UNMANIFESTED):
                problems.append(f"{list_path}: expected output {output} is in no manifest "
                                "(its stage's manifest.json is missing or does not list it)")
    return problems


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m mixedplatoon.core.provenance",
                                     description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    verify = sub.add_parser("verify", help="check results on disk against their manifests")
    verify.add_argument("roots", nargs="*", default=["results", "data/raw"],
                        help="folders searched for manifests (default: results data/raw)")
    args = parser.parse_args(argv)
    problems = [line for root in args.roots for line in verify_manifests(root)]
    problems += verify_expected_outputs(args.roots)
    for line in problems:
        print(line, file=sys.stderr)
    n = sum(len(list(Path(root).rglob(MANIFEST_NAME))) for root in args.roots)
    print(f"verified {n} manifests under {', '.join(args.roots)}: {len(problems)} problem(s)")
    return 1 if problems else 0


if __name__ == "__main__":
    raise SystemExit(main())
