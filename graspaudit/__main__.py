"""``python -m graspaudit``: the command line (``graspaudit.testing`` builds its app from here too)."""

from graspaudit.cli import build_app, main

__all__ = ["build_app", "main"]

if __name__ == "__main__":
    main()
