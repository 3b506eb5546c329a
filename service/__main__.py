"""``python -m drivepi.service [flags]`` starts the server (same as ``drivepi serve``)."""

import sys

from .cli import serve_main

sys.exit(serve_main(sys.argv[1:]))
