"""``python -m train``: an alias of ``python -m train.sac`` (the one spelling the docs use)."""

from .cli import main

if __name__ == "__main__":
    main()
