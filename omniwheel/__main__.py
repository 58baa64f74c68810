"""``python -m omniwheel``: the same command line as ``omniwheel`` (a Ctrl-C while it still
loads ends it with status 130 and one line, as at any later moment)."""

import sys

try:
    from omniwheel.bridge.cli import main
except KeyboardInterrupt:
    print("omniwheel: interrupted", file=sys.stderr)
    raise SystemExit(130) from None

raise SystemExit(main())
