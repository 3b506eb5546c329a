"""``python -m drivepi.model.world --n 100 --seed 0 --out DIR [--png]``."""

import sys

from drivepi.model.world.files import world_command

sys.exit(world_command())
