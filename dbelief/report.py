"""``python -m dbelief.report``: the command lives in :mod:`dbelief.cli.report`."""

if __name__ == "__main__":
    import sys

    from dbelief.runtime.paths import refuse_removed_options

    refuse_removed_options(sys.argv[1:])
    from dbelief.cli.report import main

    main()
