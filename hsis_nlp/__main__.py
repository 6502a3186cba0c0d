"""``python -m hsis_nlp``: the ``hsis`` command line."""

from .cli import main

if __name__ == "__main__":
    raise SystemExit(main())
