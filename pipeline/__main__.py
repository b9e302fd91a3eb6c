"""`python -m pipeline`: the `pipeline` command."""

from pipeline.cli_parser import run

if __name__ == "__main__":
    run()
