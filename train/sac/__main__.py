"""``python -m train.sac``: runs :func:`train.cli.main` (the flags, YAML and presets are
:mod:`train.config`'s). A module of its own, so the SAC code (the package) is loaded once and imports
no command line."""

from ..cli import main

if __name__ == "__main__":
    main()
