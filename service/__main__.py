"""``python -m drivepi.service [flags]`` starts the server (same as ``drivepi serve``)."""

import sys

from .server import serve
from .settings import Settings

serve(Settings.from_cli(sys.argv[1:]))
