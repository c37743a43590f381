"""Atomic outputs, manifests and their verification."""

from __future__ import annotations

import hashlib
import json
import os
import stat

import pytest

from mixedplatoon import __version__
from mixedplatoon.core import provenance
from mixedplatoon.core.provenance import (
    EXPECTED_OUTPUTS_NAME,
    MANIFEST_NAME,
    atomic_outputs,
    sha256_of,
    verify_expected_outputs,
    verify_manifests,
    write_expected_outputs,
    write_json_atomic,
    write_manifest,
)


def test_sha256_of_known_value(tmp_path):
    path = tmp_path / "abc.txt"
    path.write_bytes(b"abc")
    assert sha256_of(path) == "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
    big = tmp_path / "big.bin"
    data = bytes(range(256)) * 9000  # more than one 1 MiB block
    big.write_bytes(data)
    assert sha256_of(big) == hashlib.sha256(data).hexdigest()


def test_atomic_outputs_moves_files_into_place(tmp_path):
    finals = [tmp_path / "sub" / "a.csv", tmp_path / "sub" / "b.json"]
    with atomic_outputs(*finals) as temps:
        assert len(temps) == 2
        for tmp in temps:
            assert tmp.parent == finals[0].parent and tmp not in finals
        for tmp, final in zip(temps, finals):
            assert not final.exists()  # nothing visible until the block succeeds
            tmp.write_text(final.name)
    assert [f.read_text() for f in finals] == ["a.csv", "b.json"]
    assert sorted(p.name for p in finals[0].parent.iterdir()) == ["a.csv", "b.json"]


def test_atomic_outputs_leaves_the_final_path_untouched_when_the_block_raises(tmp_path):
    existing = tmp_path / "old.csv"
    existing.write_text("previous result\n")
    fresh = tmp_path / "new.csv"
    failing = pytest.raises(RuntimeError, match="stage failed")
    with failing, atomic_outputs(existing, fresh) as temps:
        for tmp in temps:
            tmp.write_text("half-written")
        raise RuntimeError("stage failed")
    assert existing.read_text() == "previous result\n"
    assert not fresh.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.csv"]  # no temp file left


def test_atomic_outputs_cleans_up_on_keyboard_interrupt(tmp_path):
    final = tmp_path / "x.json"
    with pytest.raises(KeyboardInterrupt), atomic_outputs(final) as (tmp,):
        tmp.write_text("{")
        raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []


def test_atomic_outputs_respect_the_umask(tmp_path):
    old = os.umask(0o022)
    try:
        plain = tmp_path / "plain.txt"
        plain.write_text("x")
        atomic = tmp_path / "atomic.txt"
        write_json_atomic(atomic, {"x": 1})
    finally:
        os.umask(old)
    assert stat.S_IMODE(atomic.stat().st_mode) == stat.S_IMODE(plain.stat().st_mode) == 0o644


def test_write_json_atomic(tmp_path):
    path = tmp_path / "out" / "tf.json"
    write_json_atomic(path, {"K": 1.0, "c": [1, 2]})
    assert json.loads(path.read_text()) == {"K": 1.0, "c": [1, 2]}
    assert [p.name for p in path.parent.iterdir()] == ["tf.json"]


def _stage(tmp_path):
    stage = tmp_path / "results" / "v" / "identify"
    stage.mkdir(parents=True)
    inp = tmp_path / "in.csv"
    inp.write_text("t_s\n0\n")
    outs = [stage / "tf.json", stage / "arx.json"]
    for i, out in enumerate(outs):
        out.write_text(f"{{\"n\": {i}}}\n")
    manifest = write_manifest(stage, "identify", [inp], outs, {"model_dt_s": 0.25})
    return stage, inp, outs, manifest


def test_write_manifest_records_hashes_params_and_software(tmp_path):
    stage, inp, outs, manifest_path = _stage(tmp_path)
    assert manifest_path == stage / MANIFEST_NAME
    manifest = json.loads(manifest_path.read_text())
    assert manifest["stage"] == "identify"
    assert manifest["params"] == {"model_dt_s": 0.25}
    assert manifest["package_version"] == __version__
    assert manifest["inputs"] == {str(inp): hashlib.sha256(b"t_s\n0\n").hexdigest()}
    assert manifest["outputs"] == {str(o): sha256_of(o) for o in outs}
    assert {"python", "numpy", "scipy", "pandas", "control"} <= set(manifest["versions"])
    assert manifest["git_commit"]
    assert manifest["created_utc"]


def test_verify_manifests_passes_untouched_results(tmp_path):
    _stage(tmp_path)
    assert verify_manifests(tmp_path / "results") == []


def test_verify_manifests_reports_an_altered_output(tmp_path):
    _, _, outs, manifest = _stage(tmp_path)
    outs[1].write_text('{"n": 42}\n')
    problems = verify_manifests(tmp_path / "results")
    assert len(problems) == 1
    assert str(manifest) in problems[0]
    assert str(outs[1]) in problems[0]
    assert "altered" in problems[0]
    assert sha256_of(outs[1])[:12] in problems[0]


def test_verify_manifests_reports_a_missing_output(tmp_path):
    _, _, outs, _ = _stage(tmp_path)
    outs[0].unlink()
    problems = verify_manifests(tmp_path / "results")
    assert len(problems) == 1
    assert str(outs[0]) in problems[0] and "missing" in problems[0]


def test_verify_manifests_reports_a_missing_input(tmp_path):
    """A stage's input deleted after it ran (a Monte Carlo batch folder whose rows the
    collection read) is a problem: the stage's outputs no longer follow from the disk."""
    _, inp, _, manifest = _stage(tmp_path)
    inp.unlink()
    (problem,) = verify_manifests(tmp_path / "results")
    assert problem == f"{manifest}: input {inp} is missing"


def test_verify_manifests_reports_an_unreadable_manifest(tmp_path):
    _, _, _, manifest = _stage(tmp_path)
    manifest.write_text('{"outputs": ')
    (problem,) = verify_manifests(tmp_path / "results")
    assert problem.startswith(f"{manifest}: not valid JSON")


def test_verify_manifests_without_any_manifest(tmp_path):
    problems = verify_manifests(tmp_path)
    assert problems == [f"no {MANIFEST_NAME} found under {tmp_path}"]


def test_verify_expected_outputs_names_missing_and_unmanifested_outputs(tmp_path):
    stage, _, outs, manifest = _stage(tmp_path)
    listing = tmp_path / "results" / EXPECTED_OUTPUTS_NAME
    log = tmp_path / "results" / "logs" / "identify.log"
    log.parent.mkdir()
    log.write_text("ran\n")
    stray = stage / "rmse.csv"
    stray.write_text("log,rmse\n")
    write_expected_outputs(listing, [str(outs[0]), str(outs[1]), str(log), str(listing)])
    assert verify_expected_outputs([tmp_path / "results"]) == []
    write_expected_outputs(listing, [str(outs[0]), str(stray), str(listing)])
    outs[0].unlink()
    assert verify_expected_outputs([tmp_path / "results"]) == [
        f"{listing}: expected output {stray} is in no manifest (its stage's manifest.json is "
        "missing or does not list it)",
        f"{listing}: expected output {outs[0]} is missing (snakemake rebuilds it)"]
    manifest.unlink()
    assert len(verify_expected_outputs([tmp_path / "results"])) == 2


def test_verify_command_exit_codes(tmp_path, capsys):
    _, _, outs, _ = _stage(tmp_path)
    root = str(tmp_path / "results")
    assert provenance.main(["verify", root]) == 1
    assert f"no {EXPECTED_OUTPUTS_NAME} under {root}" in capsys.readouterr().err
    write_expected_outputs(tmp_path / "results" / EXPECTED_OUTPUTS_NAME, map(str, outs))
    assert provenance.main(["verify", root]) == 0
    assert "verified 1 manifests" in capsys.readouterr().out
    outs[0].write_text("tampered")
    assert provenance.main(["verify", root]) == 1
    captured = capsys.readouterr()
    assert "1 problem(s)" in captured.out
    assert str(outs[0]) in captured.err
