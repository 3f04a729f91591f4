"""``python -m rimeo_ppl`` is the ``rimeo`` command line (see :mod:`rimeo_ppl.cli`)."""

from .cli import main

if __name__ == "__main__":
    raise SystemExit(main())
