"""``python -m omniwheel``: the same command line as ``omniwheel`` (a Ctrl-C while it still
loads ends it with status 130 and one line, as at any later moment)."""

import sys

try:
    from omniwheel.bridge.cli import forget_interrupt, main
except KeyboardInterrupt:
    print("omniwheel: interrupted", file=sys.stderr)
    exec("pass")  # see omniwheel.bridge.cli.forget_interrupt (not importable here)
    raise SystemExit(130) from None

raise SystemExit(forget_interrupt(main()))
