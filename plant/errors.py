"""The one base of every error omniwheel raises on purpose.

    try:
        robot = load_robot(path)
        trajectory = Planner(robot).plan(parse_request(text))
    except OmniwheelError as err:   # a robot file, a request, a recording, the wire...
        print(err)                  # one sentence that names what is wrong

Each error also derives from the built-in it stands for (``ValueError`` for bad input,
``ConnectionError`` for a service that does not answer), so ``except ValueError`` keeps
working. It lives in plant/, the lowest layer, so that every layer above can derive from it.
"""

from __future__ import annotations

__all__ = ["OmniwheelError"]


class OmniwheelError(Exception):
    """Base of every error the package raises on purpose: catch it to handle them all."""
