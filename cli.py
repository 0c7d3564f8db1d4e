"""Top-level shim: ``python cli.py ...`` runs the ``isreplay`` command line."""

from isreplay.cli import main

if __name__ == "__main__":
    main()
