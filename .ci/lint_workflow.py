"""`snakemake --lint`, failing on every lint but the three this workflow declines, with why.

Declined (each is a decision, not an oversight):
- "Specify a conda environment or container for each rule": the project installs one plain
  requirements.txt (no conda, the user's choice); every rule runs in that environment.
- "Mixed rules and functions in same snakefile": a rule's input functions stand beside the rule
  they serve (workflow/rules/<stage>.smk), so a stage reads top to bottom in one file.
- "Migrate long run directives into scripts or notebooks": two run: blocks of a few lines each
  (fetch_published_run reads where a file comes from at run time, so passing a folder reruns
  nothing; list_expected_outputs writes one JSON).
Any other lint (a path composed with +, an absolute path, a hard-coded output prefix...) fails.
"""

from __future__ import annotations

import re
import subprocess
import sys

DECLINED = ("Specify a conda environment or container for each rule",
            "Mixed rules and functions in same snakefile",
            "Migrate long run directives into scripts or notebooks")


def main(argv: list[str]) -> int:
    run = subprocess.run(["snakemake", "--lint", *argv], capture_output=True, text=True)
    text = run.stdout + run.stderr
    where, found = "", []
    for line in text.splitlines():
        if line.startswith("Lints for "):
            where = line.removeprefix("Lints for ").rstrip(":")
        elif match := re.match(r"^\s+\* (.+?):?$", line):
            found.append((where, match.group(1)))
    refused = [(w, t) for w, t in found if not t.startswith(DECLINED)]
    declined = len(found) - len(refused)
    for where, title in refused:
        print(f"lint: {where}: {title}")
    print(f"snakemake --lint: {len(refused)} lint(s) to fix, {declined} declined "
          f"({', '.join(DECLINED)}: see .ci/lint_workflow.py)")
    if not found and run.returncode != 0:
        print(text[-2000:])
        return run.returncode
    return 1 if refused else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
