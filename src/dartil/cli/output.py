"""What several ``dartil`` commands print: tables of results, counts, the paper's claims."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

#: Short headers for the printed tables (the CSV files keep the full names).
HEADERS = {
    "demonstrations": "demos",
    "extra_rollouts": "extra",
    "normalized_reward": "norm. reward",
    "sem": "± s.e.",
    "surrogate_loss_rate": "J / T",
    "epsilon": "eps",
    "x": "demos",
    "mean": "norm. reward",
    "reward": "return",
    "success_rate": "success",
    "noise_trace": "tr Sigma",
    "samples": "labelled steps",
    "interventions": "takeovers",
}


def print_frame(console: Console, frame, title: str, columns: Sequence[str]) -> None:
    """Print the index and ``columns`` of a DataFrame as a rich table."""
    table = Table(title=title)
    table.add_column(str(frame.index.name), justify="left")
    for column in columns:
        table.add_column(HEADERS.get(column, column), justify="right")
    cells = {c: formatted(frame[c]) for c in columns}
    for i, index in enumerate(frame.index):
        table.add_row(str(index), *(cells[c][i] for c in columns))
    console.print(table)


#: The printed columns that count things: whole numbers even where pandas made them floats.
COUNTS = {"demonstrations", "extra_rollouts", "samples", "x", "runs"}


def formatted(values) -> list[str]:
    """A column's cells: floats to 3 decimals, counts (:data:`COUNTS`) as whole numbers
    where they are whole (a mean over runs that agree)."""
    if values.dtype.kind != "f":
        return [str(v) for v in values]
    finite = values[np.isfinite(values)]
    if values.name in COUNTS and (finite == finite.round()).all():
        return [str(int(v)) if np.isfinite(v) else "nan" for v in values]
    return [f"{v:.3f}" for v in values]


def counted(n: int, thing: str) -> str:
    """``n thing`` or ``n things``."""
    return f"{n} {thing}{'s' * (n != 1)}"


def noise_column(frame, discrete: bool | None = None) -> str:
    """The noise level a table shows: ``epsilon`` for a discrete action space,
    ``noise_trace`` (tr Sigma) for a continuous one, BC's and DAgger's rows included (their
    zeros are tr Sigma's); where the space is not said, by whether any noise was Gaussian."""
    if discrete is None:
        discrete = not ("noise_trace" in frame and frame["noise_trace"].any())
    return "epsilon" if discrete else "noise_trace"


def normalized(run) -> str:
    """What a run's normalised reward is, in words."""
    if run.normalization == "random":
        return (
            f"normalised reward (R - R_rand) / (R_sup - R_rand), R_rand = {run.random_return:.3f}"
        )
    return "normalised reward R / R_sup"


def print_claims(console: Console, frame, spec, whose: str = "this run") -> None:
    """The paper's claims about the figure ``spec``, against ``frame``'s results."""
    from dartil.experiments.claims import claims

    found = claims(frame, spec)
    if found:
        table = Table(title=f"{spec.run_name}: the paper's claims against {whose}")
        for column in ("claim", "paper", "measured"):
            table.add_column(column)
        for claim in found:
            table.add_row(claim.claim, claim.paper, claim.measured)
        console.print(table)


def film(
    env, actor, seed: int, steps: int, out: Path | Sequence[Path], fps: float | None = None,
    max_frames: int | None = None,
) -> tuple[int, float, dict]:  # fmt: skip
    """One rollout of ``actor`` (a supervisor, or a policy) in ``env`` (made with
    ``render_mode="rgb_array"``; :func:`dartil.rollout.filmed_rollout`), the GIF (or, for
    a path ending in ``.mp4``, the H.264 video) of its frames written atomically to each
    ``out``, in real time. Its steps, its return and its last step's info."""
    from dartil.rollout import filmed_rollout

    shot = filmed_rollout(env, actor, seed, steps, fps, max_frames)
    for path in [out] if isinstance(out, str | Path) else out:
        _write_frames(Path(path), shot.frames, shot.seconds)
    return shot.length, shot.total, shot.info


def _write_frames(path: Path, frames: list, seconds: float) -> None:
    """The frames as an mp4 (H.264 by PyAV, a name ending in .mp4) or a GIF, each frame
    ``seconds`` long, written atomically."""
    from PIL import Image

    from dartil.files import atomic_writer

    if path.suffix.lower() == ".mp4":
        from dartil.video import write_video

        write_video(path, np.stack(frames), 1.0 / seconds)
        return
    images = [Image.fromarray(frame) for frame in frames]
    with atomic_writer(path) as file:
        images[0].save(
            file,
            format="GIF",
            save_all=True,
            append_images=images[1:],
            duration=max(int(1000 * seconds), 20),  # (GIF viewers slow below 20 ms)
            loop=0,
        )
