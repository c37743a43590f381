"""The artifact gate under the name ../shared/DESIGN.md gives it: ``python -m mixedplatoon.checks
--strict`` runs :func:`mixedplatoon.report.checks.main`, where the checks live."""

import sys

from mixedplatoon.report.checks import main

if __name__ == "__main__":
    sys.exit(main())
