"""``python -m gridtick``: the command line."""

from gridtick._cli import main

if __name__ == "__main__":
    raise SystemExit(main())
