"""``python -m omniwheel``: the same command line as ``omniwheel``."""

from omniwheel.bridge.cli import main

raise SystemExit(main())
