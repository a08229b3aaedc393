"""``python -m graspaudit``: the command line (``graspaudit.testing`` builds its app from here too).

This module is the command line's own entry point, so it alone outside the ``cli`` subpackage
imports it; library code never does (tests/test_house.py).
"""

from .cli import build_app, main

__all__ = ["build_app", "main"]

if __name__ == "__main__":
    main()
