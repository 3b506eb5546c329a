"""The client-side ``drivepi`` subcommands: ask, occupancy, plan, bev, upload, scene from-nuscenes.

They use ``drivepi.clients`` only (httpx, numpy, msgpack), so they work from a client-only install.
SCENE is a ``drivepi.scene/1`` file (uploaded first; uploads are idempotent) or the 64-hex id of a
scene the server already holds. Server errors print the server's message (it names the field and the
reason) and exit 1, without a traceback.

Example::

    drivepi ask worlds/scene_00000.msgpack "What is the safe action of the ego car?"
    drivepi occupancy 3f1c…e9 --out grid.npz --url http://gpu-box:8000
"""

from __future__ import annotations

import argparse
import functools
import os
import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .client import Client

DEFAULT_URL = "http://127.0.0.1:8000"
SCENE_ID = re.compile(r"[0-9a-f]{64}")
SCENE_HELP = "a drivepi.scene/1 msgpack file (uploaded first) or the 64-hex id of a scene the server holds"
MOVING_MPS = 0.5  # a voxel moving faster than this counts as moving in the occupancy summary


class CommandError(Exception):
    """A problem with what the user asked for, printed as ``error: <message>``."""


def add_commands(subparsers: argparse._SubParsersAction) -> None:
    from .wire import COMMANDS

    server = argparse.ArgumentParser(add_help=False)
    group = server.add_argument_group("server")
    group.add_argument("--url", default=os.environ.get("DRIVEPI_URL", DEFAULT_URL),
                       help=f"server address (env DRIVEPI_URL, default {DEFAULT_URL})")
    group.add_argument("--api-key", default=os.environ.get("DRIVEPI_API_KEY"),
                       help="sent as 'Authorization: Bearer <key>' (env DRIVEPI_API_KEY)")
    group.add_argument("--timeout", type=float, default=60.0, help="seconds to wait for each answer (default 60)")

    ask = subparsers.add_parser("ask", parents=[server], help="ask a question about a scene; the answer streams in")
    ask.add_argument("scene", metavar="SCENE", help=SCENE_HELP)
    ask.add_argument("question", help="e.g. 'What is the safe action of the ego car?'")
    ask.add_argument("--max-tokens", type=int, default=None, help="longest answer in tokens (server default 64)")
    ask.add_argument("--temperature", type=float, default=None, help="0 (the default) is greedy")
    ask.add_argument("--top-p", type=float, default=None)
    ask.add_argument("--seed", type=int, default=None, help="makes a sampled answer reproducible")
    ask.add_argument("--stop", action="append", default=None, help="a string that ends the answer (repeatable)")
    ask.add_argument("--no-stream", action="store_true", help="print the answer once it is complete")
    ask.set_defaults(func=run_ask)

    occupancy = subparsers.add_parser("occupancy", parents=[server], help="fetch a scene's 3D occupancy and flow")
    occupancy.add_argument("scene", metavar="SCENE", help=SCENE_HELP)
    occupancy.add_argument("--out", type=Path, default=None,
                           help="write labels uint8 [200,200,16] and flow float32 [200,200,16,2] to this .npz")
    occupancy.add_argument("--no-flow", action="store_true", help="labels only")
    occupancy.set_defaults(func=run_occupancy)

    plan = subparsers.add_parser("plan", parents=[server], help="print the planned trajectory (6 waypoints, 0.5 s)")
    plan.add_argument("scene", metavar="SCENE", help=SCENE_HELP)
    plan.add_argument("--samples", type=int, default=1, help="trajectory samples to draw (default 1)")
    plan.add_argument("--seed", type=int, default=None, help="which plan (server default 0, the one bev draws)")
    plan.add_argument("--json", action="store_true", help="print the server's JSON instead of a table")
    plan.set_defaults(func=run_plan)

    bev = subparsers.add_parser("bev", parents=[server], help="save a bird's-eye-view picture of the predicted occupancy")
    bev.add_argument("scene", metavar="SCENE", help=SCENE_HELP)
    bev.add_argument("--out", type=Path, required=True, help="PNG file to write")
    bev.add_argument("--z-min", type=float, default=None,
                     help="lowest height shown, metres (server default 0.2: above the ground; -1 adds it)")
    bev.add_argument("--z-max", type=float, default=None, help="highest height shown, metres (server default 5.4)")
    bev.set_defaults(func=run_bev)

    upload = subparsers.add_parser("upload", parents=[server], help="upload scene files; prints each one's id and file")
    upload.add_argument("scenes", metavar="SCENE", nargs="+", type=Path,
                        help="drivepi.scene/1 files, or folders of *.msgpack files (as `drivepi world` writes)")
    upload.set_defaults(func=run_upload)

    scene = subparsers.add_parser("scene", help="make scene files")
    scene_commands = scene.add_subparsers(dest="scene_command", required=True, metavar="{from-nuscenes}")
    convert = scene_commands.add_parser(
        "from-nuscenes", help="convert a nuScenes keyframe to a drivepi.scene/1 file",
        description="Either loose files described by a frame.json (--frame), or a nuScenes dataroot's JSON "
                    "tables (--dataroot, --version, --sample), read directly: nuscenes-devkit is not needed.")
    source = convert.add_mutually_exclusive_group(required=True)
    source.add_argument("--frame", type=Path, help="frame.json (or its folder): files plus their calibration")
    source.add_argument("--dataroot", type=Path, help="nuScenes dataroot holding <version>/sample.json …")
    convert.add_argument("--version", default="v1.0-mini", help="table folder under the dataroot (default v1.0-mini)")
    convert.add_argument("--sample", help="sample token (with --dataroot)")
    convert.add_argument("--sweeps", type=int, default=9,
                         help="previous LiDAR sweeps to merge with --dataroot (default 9: ten in all, as the model was trained)")
    convert.add_argument("--command", choices=COMMANDS, default=None, help="navigation command (nuScenes has none)")
    convert.add_argument("--out", type=Path, required=True, help="scene file to write (.msgpack)")
    convert.set_defaults(func=run_from_nuscenes)


# ---------------------------------------------------------------------------------------------- plumbing


def command(func: Callable[[argparse.Namespace], None]) -> Callable[[argparse.Namespace], None]:
    """Run a subcommand, turning every expected failure into one ``error:`` line on stderr and exit 1."""

    @functools.wraps(func)
    def run(args: argparse.Namespace) -> None:
        import httpx

        from .client import DrivePIError
        from .wire import WireError

        try:
            func(args)
        except DrivePIError as exc:
            hint = ""
            if exc.status == 404 and SCENE_ID.fullmatch(str(getattr(args, "scene", ""))):
                hint = " (pass the scene file instead of its id and it is uploaded)"
            _fail(f"{exc}{hint}")
        except httpx.TimeoutException:
            _fail(f"no answer from {args.url} within --timeout {args.timeout:g} s")
        except httpx.TransportError as exc:
            _fail(f"cannot reach {args.url} ({exc}); is `drivepi serve` running? Set --url or DRIVEPI_URL")
        except (CommandError, WireError) as exc:
            _fail(str(exc))
        except OSError as exc:
            _fail(f"{exc.filename or ''}: {exc.strerror or exc}".lstrip(": "))

    return run


def _fail(message: str) -> None:
    print(f"error: {message}", file=sys.stderr)
    sys.exit(1)


def connect(args: argparse.Namespace) -> Client:
    from .client import Client

    return Client(args.url, api_key=args.api_key, timeout=args.timeout)


def resolve_scene(client: Client, value: str) -> str:
    """The id of SCENE: a file is uploaded (idempotent), a 64-hex id is taken as it is."""
    path = Path(value)
    if path.is_file():
        return client.upload_scene(path.read_bytes())
    if SCENE_ID.fullmatch(value):
        return value
    raise CommandError(f"SCENE: {value!r} is neither a scene file nor a scene id (64 hex characters)")


# ---------------------------------------------------------------------------------------------- commands


@command
def run_ask(args: argparse.Namespace) -> None:
    params = {"max_new_tokens": args.max_tokens, "temperature": args.temperature, "top_p": args.top_p,
              "seed": args.seed, "stop": args.stop}
    params = {key: value for key, value in params.items() if value is not None}
    with connect(args) as client:
        sid = resolve_scene(client, args.scene)
        if args.no_stream:
            print(client.answer(sid, args.question, **params))
            return
        for token in client.stream_answer(sid, args.question, **params):
            sys.stdout.write(token)
            sys.stdout.flush()
        sys.stdout.write("\n")


def occupancy_summary(labels: Any, flow: Any) -> str:
    """'N of M voxels occupied: car 12, … (the six commonest); K moving (≥ 0.5 m/s), fastest V m/s'."""
    import numpy as np

    from .wire import CLASSES, FREE_LABEL

    counts = np.bincount(labels.ravel(), minlength=len(CLASSES))
    occupied = int(counts.sum() - counts[FREE_LABEL])
    present = [c for c in np.argsort(-counts, kind="stable") if c != FREE_LABEL and counts[c]]
    top = ", ".join(f"{CLASSES[c]} {counts[c]}" for c in present[:6]) + (", …" if len(present) > 6 else "")
    text = f"{occupied} of {labels.size} voxels occupied" + (f": {top}" if top else "")
    if flow is not None:
        speed = np.linalg.norm(flow, axis=-1)[labels != FREE_LABEL]
        moving = int((speed >= MOVING_MPS).sum())
        text += f"; {moving} moving (≥ {MOVING_MPS} m/s)" + (f", fastest {speed.max():.1f} m/s" if moving else "")
    return text


@command
def run_occupancy(args: argparse.Namespace) -> None:
    import numpy as np

    from .wire import CLASSES, FREE_LABEL, RANGE_MIN, VOXEL_SIZE

    with connect(args) as client:
        sid = resolve_scene(client, args.scene)
        occupancy = client.occupancy(sid, encoding="sparse", flow=not args.no_flow)  # sparse: less to send
    print(f"scene {sid}: {occupancy_summary(occupancy.labels, occupancy.flow)}")
    if args.out is None:
        return
    arrays: dict[str, np.ndarray] = {
        "labels": occupancy.labels, "voxel_size": np.asarray(VOXEL_SIZE, dtype=np.float32),
        "range_min": np.asarray(RANGE_MIN, dtype=np.float32), "classes": np.asarray(CLASSES),
        "free_label": np.asarray(FREE_LABEL, dtype=np.uint8), "scene_id": np.asarray(sid),
    }
    if occupancy.flow is not None:
        arrays["flow"] = occupancy.flow.astype(np.float32)
    with open(args.out, "wb") as file:  # a file object, so numpy does not append .npz to the name
        np.savez_compressed(file, **arrays)
    shapes = ", ".join(f"{key} {arrays[key].dtype} {list(arrays[key].shape)}" for key in ("labels", "flow") if key in arrays)
    print(f"wrote {args.out} ({shapes})")


@command
def run_plan(args: argparse.Namespace) -> None:
    import json

    with connect(args) as client:
        sid = resolve_scene(client, args.scene)
        trajectory = client.trajectory(sid, samples=args.samples, seed=args.seed)
    if args.json:
        print(json.dumps(trajectory.to_json()))
        return
    print(f"scene {sid}: command {trajectory.command or 'none'}, {trajectory.frame} frame (x forward, y left)")
    print(f"{'t (s)':>6} {'x (m)':>8} {'y (m)':>8}")
    for step, (x, y) in enumerate(trajectory.waypoints, start=1):
        print(f"{step * trajectory.dt:>6.1f} {x:>8.2f} {y:>8.2f}")
    if trajectory.samples is not None:
        final = trajectory.samples[:, -1]  # (S, 2) where each sample ends
        print(f"{len(final)} samples end within x {final[:, 0].min():.2f}…{final[:, 0].max():.2f} m, "
              f"y {final[:, 1].min():.2f}…{final[:, 1].max():.2f} m")


@command
def run_bev(args: argparse.Namespace) -> None:
    from .wire import image_size

    with connect(args) as client:
        sid = resolve_scene(client, args.scene)
        png = client.bev_png(sid, args.z_min, args.z_max)
    width, height = image_size(png, "bev.png")
    args.out.write_bytes(png)
    print(f"wrote {args.out} ({width}×{height} PNG of scene {sid})")


def scene_files(paths: list[Path]) -> list[Path]:
    """The files named, with each folder replaced by the *.msgpack files in it."""
    files: list[Path] = []
    for path in paths:
        if path.is_dir():
            found = sorted(path.glob("*.msgpack"))
            if not found:
                raise CommandError(f"SCENE: folder {path} holds no *.msgpack scene files")
            files.extend(found)
        elif path.is_file():
            files.append(path)
        else:
            raise CommandError(f"SCENE: {path} is not a file or folder")
    return files


@command
def run_upload(args: argparse.Namespace) -> None:
    from .client import DrivePIError

    files = scene_files(args.scenes)
    try:
        from tqdm import tqdm
    except ImportError:  # a client-only install has no tqdm: count on stderr instead
        tqdm = None
    bar = tqdm(total=len(files), unit="scene", file=sys.stderr) if tqdm is not None else None
    failed = 0
    with connect(args) as client:
        for done, path in enumerate(files, start=1):
            try:
                line = f"{client.upload_scene(path.read_bytes())}  {path}"
                stream = sys.stdout
            except DrivePIError as exc:  # one bad file does not stop the others
                failed += 1
                line, stream = f"error: {path}: {exc}", sys.stderr
            if bar is not None:
                bar.write(line, file=stream)
                bar.update()
            else:
                print(line, file=stream)
                print(f"uploaded {done}/{len(files)}", file=sys.stderr)
    if bar is not None:
        bar.close()
    if failed:
        raise CommandError(f"{failed} of {len(files)} scenes were not uploaded")


@command
def run_from_nuscenes(args: argparse.Namespace) -> None:
    import numpy as np

    from .nuscenes import scene_from_dataroot, scene_from_frame
    from .wire import Ego, encode_scene, scene_id

    if args.frame is not None:
        if args.sample is not None:
            raise CommandError("--sample: goes with --dataroot; a frame.json holds one keyframe")
        scene = scene_from_frame(args.frame, ego=Ego(command=args.command) if args.command else None)
    else:
        if args.sample is None:
            raise CommandError("--sample: a sample token is needed with --dataroot")
        scene = scene_from_dataroot(args.dataroot, args.sample, args.version, args.sweeps, args.command)
    body = encode_scene(scene)
    args.out.write_bytes(body)
    points = scene.lidar_points if scene.lidar_points is not None else np.zeros((0, 5), np.float32)
    sweeps = len(np.unique(points[:, 4]))
    ego = scene.ego
    status = "none (the model sees zeros, masked)" if ego is None else (
        f"velocity ({ego.velocity[0]:.2f}, {ego.velocity[1]:.2f}) m/s, yaw rate {ego.yaw_rate:.3f} rad/s, "
        f"command {ego.command or 'none'}")
    print(f"wrote {args.out}: {len(points)} points ({sweeps} sweep{'s' if sweeps != 1 else ''}), "
          f"{len(scene.cameras)} cameras, ego {status}; {len(body) / 1e6:.1f} MB, scene id {scene_id(body)}")
