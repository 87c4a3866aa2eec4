"""pytest set-up shared by every test file.

Shared helpers live in tests/helpers.py, imported as ``tests.helpers``: the repo must be
on ``sys.path`` however pytest was started (``pytest`` puts only tests/ there, in its
default import mode), as it is for the swarm processes the tests start from the repo.
"""

from __future__ import annotations

import sys
from pathlib import Path

REPO = str(Path(__file__).resolve().parents[1])
if REPO not in sys.path:
    sys.path.insert(0, REPO)
