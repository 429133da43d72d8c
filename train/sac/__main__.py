"""``python -m train.sac``: the command line (flags, YAML, presets) is :mod:`train.cli`'s. A module of
its own, so the SAC code (the package) is loaded once and imports no command line."""

from ..cli import main

if __name__ == "__main__":
    main()
