"""``python -m handprior_server serve ...``: the same as ``handprior serve`` (for tests and containers)."""

import sys

from handprior_runtime.cli import main

if __name__ == "__main__":
    # Through handprior's own main(), so errors are the same one line as the command's.
    sys.exit(main(sys.argv[1:]))
