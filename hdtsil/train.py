"""``python -m hdtsil.train``: the training command line (:mod:`hdtsil.cli.train`)."""

from hdtsil.cli.train import main

if __name__ == "__main__":
    raise SystemExit(main())
