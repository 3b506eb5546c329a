"""``python -m drivepi.service.core --fd N --settings JSON``: the engine core process the server spawns.

It loads the model the settings name, runs the engine's lanes and serves them over the socket it was
handed (``service/engine/core.py`` has the protocol). It exits when the server says stop or its socket
closes, so a server that dies takes its core with it.
"""

from __future__ import annotations

import argparse
import logging
import signal
import socket
import sys

from .engine.core import EngineCore, RecordingObserver
from .engine.engine import Engine
from .engine.ipc import Channel
from .runtime import engine_config, load_served_model, model_card, tune_allocator
from .settings import Settings


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m drivepi.service.core")
    parser.add_argument("--fd", type=int, required=True, help="the socket to the server, inherited")
    parser.add_argument("--settings", required=True, help="the server's settings, as JSON")
    args = parser.parse_args(argv)
    # The server owns shutdown: it drains, then says stop (or its socket closes). A Ctrl-C or SIGTERM sent to the
    # whole process group must not end the core before the drain it is part of.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    settings = Settings.model_validate_json(args.settings)
    logging.basicConfig(level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s %(message)s")
    channel = Channel(socket.socket(fileno=args.fd))
    tune_allocator()
    try:
        model = load_served_model(settings)
    except Exception:
        logging.getLogger("drivepi.service").exception("model failed to load")
        channel.close()
        return 1
    observer = RecordingObserver()
    engine = Engine(model, engine_config(settings), observer=observer)
    EngineCore(engine, channel, observer).serve(model_card(model), model.config.to_json_string())
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
