"""Moved to :mod:`lepex_ros.bag` (it needs no ROS). This name stays for ``python -m lepex_ros.ros.bag
recover CUT_BAG NEW_BAG`` (docs/safety.md) and for code importing it: everything is re-exported."""
import sys

from ..bag.mcap_scan import *  # noqa: F401,F403
from ..bag.writer import *  # noqa: F401,F403
from ..bag.writer import DEFAULT_CHUNK_SIZE, main, message_definition  # noqa: F401

if __name__ == "__main__":
    sys.exit(main())
