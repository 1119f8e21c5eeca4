"""`python -m netem` / `teleop-netem SCENARIO --session S`: the network emulator process."""

import sys

from netem.relay import main


def run() -> int:
    return main()


if __name__ == "__main__":
    sys.exit(main())
