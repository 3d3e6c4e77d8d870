"""``python -m pomona.ros [ARGS]`` is ``pomona ros-node [ARGS]`` (``--debug`` may come anywhere)."""

import sys

from pomona.cli import main

if __name__ == "__main__":
    args = sys.argv[1:]
    debug = ["--debug"] if "--debug" in args else []
    sys.exit(main([*debug, "ros-node", *(a for a in args if a != "--debug")]))
