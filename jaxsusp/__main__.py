"""``python -m jaxsusp``: the same as the ``jaxsusp`` console script."""

from .cli import main

if __name__ == "__main__":
    raise SystemExit(main())
