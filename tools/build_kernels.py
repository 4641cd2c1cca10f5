"""Build the AOT kernels in a checkout: ``.venv/bin/python tools/build_kernels.py [--force]``.

The builder lives in the package (:mod:`fnc_service.model.kernels.build`) so that an installed
daemon can build them too: ``fnc-service build-kernels``.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from fnc_service.model.kernels.build import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
