"""``python -m lepex_ros.bag recover CUT_BAG NEW_BAG`` (:func:`lepex_ros.bag.writer.main`)."""
import sys

from .writer import main

sys.exit(main())
