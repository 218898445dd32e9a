import sys

from .cli import main

if __name__ == "__main__":      # not when a spawned worker process (``--jobs``) imports it as its main module
    sys.exit(main())
