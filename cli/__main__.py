"""``python -m vtwin.cli``: the ``vtwin`` command (how ``vtwin up`` starts its children)."""

from __future__ import annotations

import sys

from vtwin.cli import main

sys.exit(main())
