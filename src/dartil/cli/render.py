"""``dartil render``: a GIF (or an mp4 video) of a supervisor rollout."""

from __future__ import annotations

import argparse
from pathlib import Path

from rich.console import Console

from dartil.cli.options import non_negative, positive
from dartil.cli.output import film

#: What the command writes, by option: a "file" or a "directory" (checked before any work).
OUTPUTS = {"out": "file", "video": "file"}


def add(commands) -> None:
    parser = commands.add_parser("render", help="write a GIF (or an mp4) of a supervisor rollout")
    parser.add_argument("env", choices=("driving", "gridworld"), help="which simulator")
    parser.add_argument(
        "--out",
        default="rollout.gif",
        help="a .gif, or a .mp4 (dartil[lerobot]: PyAV) path (default rollout.gif)",
    )
    parser.add_argument(
        "--video", metavar="MP4", help="also write the rollout as an mp4 video (H.264)"
    )
    parser.add_argument(
        "--seed", type=non_negative, default=0, help="root seed of the rollout (as train's)"
    )
    parser.add_argument("--steps", type=positive, default=100, help="at most this many steps")


def run(args: argparse.Namespace, console: Console) -> int:
    from dartil.experiments.domains import DOMAINS

    out = Path(args.out)
    if out.suffix.lower() not in (".gif", ".mp4"):
        raise ValueError(
            f"--out {args.out}: render writes a GIF or an mp4; give a file name ending in .gif "
            "or .mp4"
        )
    options = {"render_mode": "rgb_array"}
    if args.env == "driving":
        options["observation"] = "state"  # the picture is the render; skip the CNN's view
    setting = DOMAINS[args.env].setting(0, **options)
    outputs = [out, *([Path(args.video)] if args.video else [])]
    steps, total, info = film(
        setting.make_env(), setting.supervisor, args.seed, args.steps, outputs
    )
    distance = f", {info['distance']:.1f} m" if "distance" in info else ""
    written = " and ".join(str(path) for path in outputs)
    console.print(f"{steps} steps, return {total:g}{distance}: wrote {written}")
    return 0
