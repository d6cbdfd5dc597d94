"""dartil datasets in the formats other libraries read: Minari and ``imitation``.

- :func:`to_minari` writes a :class:`dartil.data.Dataset` as a Minari dataset (``minari``
  0.5, the ``dartil[minari]`` extra) through ``minari.create_dataset_from_buffers`` and
  ``EpisodeBuffer`` s, in Minari's Arrow format, without JPEG (lossless). Each episode
  has T + 1 observations (its final one included) and T actions: the *executed* actions,
  as Minari expects. ``infos`` carry dartil's own columns, T + 1 entries like Minari's
  (the last one padding: -1, NaN for continuous labels, False for a boolean env info):
  ``label`` (the supervisor's
  intended action, the training target), ``actor`` (0 supervisor, 1 learner),
  ``iteration``, ``beta``, ``epsilon`` and ``noise_trace`` (the behaviour that collected
  it), and as ``env_<key>`` the env's own kept ``info`` entries.
- :func:`from_minari` reads a local Minari dataset back (anyone's: labels are dartil's
  ``label`` info where present, else the actions taken), to start a run from it with
  ``train(..., initial_data=dataset)``.
- :func:`to_imitation` writes the layout of ``imitation``'s ``TrajectoryWithRew``: a
  Hugging Face ``datasets`` dataset saved to a directory, one row per trajectory with
  ``obs`` (T + 1), ``acts`` (T), ``infos`` (T JSON strings), ``terminal`` and ``rews``,
  which ``imitation.data.serialize.load`` reads. It needs ``datasets`` (the
  ``dartil[imitation]`` extra), not ``imitation`` itself.

Minari keeps its datasets under ``~/.minari/datasets`` or ``$MINARI_DATASETS_PATH``.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import warnings
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from dartil.data.frames import EPISODE_FIELDS, STEP_FIELDS
from dartil.data.source import spec_source
from dartil.files import default_mode
from dartil.plugins import import_extra
from dartil.rollout import Actor, Purpose

__all__ = ["from_minari", "to_imitation", "to_minari"]

#: dartil's per-step columns in Minari's ``infos``.
MINARI_INFOS = ("label", "actor", "iteration", "beta", "epsilon", "noise_trace")


def _padded(values: np.ndarray):
    """``values`` with one more row: -1 for integers, NaN for floats, False for booleans
    (Minari's T + 1).

    One value per step goes as a list: minari 0.5.4's Arrow storage writes a 1-d array's
    empty shape in a way it cannot read back.
    """
    values = np.asarray(values)
    fill = {"f": np.nan, "b": False}.get(values.dtype.kind, -1)
    pad = np.full((1, *values.shape[1:]), fill, dtype=values.dtype)
    padded = np.concatenate([values, pad])
    return padded.tolist() if padded.ndim == 1 else padded


def _episode_steps(dataset: Any, rows: np.ndarray, k: int) -> dict[str, Any]:
    """One episode's arrays: T + 1 observations, T of the rest."""
    final = dataset.episode_final_observations[np.array([k])]
    return {
        "observations": np.concatenate([dataset.observations[rows], final]),
        **{name: getattr(dataset, name)[rows] for name in STEP_FIELDS if name != "observations"},
        "infos": {key: values[rows] for key, values in dataset.infos.items()},
    }


def _episode_buffer(EpisodeBuffer, dataset: Any, rows: np.ndarray, k: int):
    """Episode ``k`` (its step ``rows``) as Minari's EpisodeBuffer: the labels, actors
    and the behaviour's levels in its infos, beside the env's own."""
    steps = _episode_steps(dataset, rows, k)
    per_episode = {
        "iteration": np.full(len(rows), dataset.episode_iteration[k]),
        **{
            name: np.full(len(rows), getattr(dataset, "episode_" + name)[k])
            for name in ("beta", "epsilon", "noise_trace")
        },
    }
    per_episode |= {  # (the episode's own key and length: a round trip keeps them)
        "episode": np.full(len(rows), dataset.episode_index[k]),
        "length": np.full(len(rows), dataset.episode_length[k]),
    }
    infos = {
        "label": _padded(steps["labels"]),
        "actor": _padded(steps["actors"].astype(np.int8)),
        "step": _padded(steps["steps"]),
        "row": _padded(rows.astype(np.int64)),
        **{name: _padded(values) for name, values in per_episode.items()},
    }
    # (flat keys: minari 0.5.4 reads a nested info dict back as one array)
    infos |= {f"env_{key}": _padded(values) for key, values in steps["infos"].items()}
    seed = int(dataset.episode_seed[k])
    return EpisodeBuffer(
        id=k,
        seed=seed if seed >= 0 else None,
        observations=steps["observations"],
        actions=steps["actions"],
        rewards=list(steps["rewards"]),
        terminations=list(steps["terminated"]),
        truncations=list(steps["truncated"]),
        infos=infos,
    )


def to_minari(
    dataset: Any,
    dataset_id: str,
    *,
    env: Any = None,
    observation_space=None,
    action_space=None,
    algorithm_name: str = "dartil",
    author: str | None = None,
    description: str | None = None,
    **minari_options,
):
    """Write ``dataset`` as the local Minari dataset ``dataset_id``; the ``MinariDataset``.

    ``env`` (a Gymnasium id, ``EnvSpec`` or env) is what Minari records to recover the
    environment; without it give ``observation_space`` and ``action_space``.
    ``algorithm_name`` ("dartil"), ``author`` and ``description`` are Minari's metadata
    (the description by default says that the supervisor's labels are in
    ``infos["label"]``). Other keywords go to ``minari.create_dataset_from_buffers``.

    Checked before anything is written: the id's form (``(namespace/)name-v<version>``),
    that no dataset has it yet, the spaces, and that the dataset's observations, labels
    and actions fit them. If Minari fails midway all the same, its partial dataset is
    removed, so that the id stays free.
    """
    minari = import_extra("minari", "minari")
    from minari.data_collector import EpisodeBuffer

    if not dataset.n_episodes:
        raise ValueError("the dataset has no episodes to export")
    path = _free_dataset_path(dataset_id)
    spaces = _spaces(env, observation_space, action_space)
    _check_fits(dataset, *spaces)
    buffers = [
        _episode_buffer(EpisodeBuffer, dataset, rows, k)
        for k, rows in enumerate(dataset.episode_rows())
    ]
    minari_options.setdefault("data_format", "arrow")
    minari_options.setdefault("jpeg_encoding", False)
    with warnings.catch_warnings():  # its advice on optional metadata left unset
        warnings.filterwarnings("ignore", message=".* is set to None", category=UserWarning)
        if env is None:  # (spaces given instead, as the docstring offers)
            warnings.filterwarnings("ignore", message="env_spec is None", category=UserWarning)
        try:
            return minari.create_dataset_from_buffers(
                dataset_id,
                buffers,
                env=env,
                observation_space=observation_space,
                action_space=action_space,
                algorithm_name=algorithm_name,
                author=author,
                description=description
                or "collected with dartil (supervisor labels in infos['label'])",
                **minari_options,
            )
        except BaseException:
            shutil.rmtree(path, ignore_errors=True)  # (it was free: this call made it)
            raise


def _free_dataset_path(dataset_id: str) -> Path:
    """The directory of a new local Minari dataset ``dataset_id``, checked to be a
    well-formed id (with its version) that no dataset has yet."""
    from minari.dataset.minari_dataset import parse_dataset_id
    from minari.storage.datasets_root_dir import get_dataset_path

    form = "(namespace/)name-v<version>, e.g. 'dartil/gridworld-dagger-v0'"
    try:
        parse_dataset_id(dataset_id)
    except (ValueError, TypeError):  # (TypeError: minari 0.5.4 on an id without version)
        raise ValueError(f"dataset_id must be of the form {form}, got {dataset_id!r}") from None
    path = get_dataset_path(dataset_id)
    if path.exists():
        raise ValueError(
            f"a Minari dataset {dataset_id!r} exists already ({path}): Minari does not "
            "overwrite one; give another name or version, or minari.delete_dataset it"
        )
    return path


def _spaces(env: Any, observation_space, action_space) -> tuple[gym.Space, gym.Space]:
    """The spaces Minari records: those given, else the env's. dartil holds a Dict or
    Tuple observation flattened, so the observation space must be the flat one (Minari's
    encoder would fail midway)."""
    if env is not None and (observation_space is None or action_space is None):
        made = gym.make(env) if isinstance(env, str | gym.envs.registration.EnvSpec) else env
        observation_space = observation_space or made.observation_space
        action_space = action_space or made.action_space
        if made is not env:
            made.close()
    if observation_space is None or action_space is None:
        raise ValueError(
            "give env= (a Gymnasium id, EnvSpec or env), or both observation_space= and "
            "action_space=: Minari records the spaces of a dataset"
        )
    if isinstance(observation_space, gym.spaces.Dict | gym.spaces.Tuple):
        raise ValueError(
            f"the env's observation space is {type(observation_space).__name__}, which "
            "dartil stores flattened: give observation_space=gymnasium.spaces."
            "flatten_space(space) (the dataset's observations are that space's)"
        )
    return observation_space, action_space


def _check_fits(dataset: Any, observation_space: gym.Space, action_space: gym.Space):
    """The dataset's observations, labels and actions are of these spaces (data of
    another env is refused here, not by Minari's encoder halfway through)."""
    dataset.check_fits(observation_space, action_space, whose="the dataset's")


def from_minari(cls, dataset_id: str, directory: str | os.PathLike | None = None) -> Any:
    """The local Minari dataset ``dataset_id`` as a :class:`Dataset` (all of it in memory,
    or its observations in files under ``directory``).

    Labels are the ``label`` info a dartil export wrote, else the actions taken (someone
    else's demonstrations: what the demonstrator did is what it meant). Episodes keep the
    iteration a dartil export recorded (else 0), purpose TRAIN; the noise levels are NaN
    where unknown. The dataset's ``source`` is the env Minari recorded (its spec), as
    :func:`dartil.data.source.env_source` writes it.

    A dartil export comes back as it was: its episodes' keys (iteration, index) and
    lengths, its steps' t, and its rows in the exported dataset's order (its infos
    ``episode``, ``length``, ``step`` and ``row``). Anyone else's comes in the order
    Minari stores its episodes, each in time order, numbered by Minari's episode ids.
    """
    minari = import_extra("minari", "minari")
    source = minari.load_dataset(dataset_id)
    dataset = cls(directory)
    indices = list(source.episode_indices)
    metadata = source.storage.get_episode_metadata(indices)
    parts = []
    for episode, about in zip(source.iterate_episodes(indices), metadata, strict=True):
        steps, episodes, infos, rows = _from_episode(episode, dataset_id)
        seed = about.get("seed")  # (the reset seed, where the episode recorded one)
        episodes["seed"][:] = -1 if seed is None else int(seed)
        if rows is None:  # (not a dartil export: episode by episode, as Minari keeps them)
            dataset.extend(steps, episodes, infos)
        else:
            parts.append((steps, episodes, infos, rows))
    if parts:
        dataset.extend(*_in_exported_order(parts))
    if not len(dataset):
        raise ValueError(f"the Minari dataset {dataset_id!r} has no steps")
    dataset.source = spec_source(source.spec.env_spec)  # (None where Minari kept no env)
    return dataset


def _from_episode(episode, dataset_id: str):
    observations = episode.observations
    if not isinstance(observations, np.ndarray):
        raise ValueError(
            f"the Minari dataset {dataset_id!r} has structured observations "
            f"({type(observations).__name__}); dartil's Dataset holds arrays"
        )
    actions = np.asarray(episode.actions)
    n = len(actions)
    infos = episode.infos or {}

    def info(name: str, default):
        values = infos.get(name)
        return np.asarray(values)[:n] if values is not None else default

    iteration = int(info("iteration", np.zeros(1))[0]) if n else 0  # a dartil export's
    # (a dartil export's own episode number and length; else Minari's id and the steps)
    index = int(info("episode", np.full(1, episode.id))[0]) if n else int(episode.id)
    length = int(info("length", np.full(1, n))[0]) if n else 0
    steps = {
        "observations": observations[:n],
        "labels": info("label", actions).astype(actions.dtype, copy=False),
        "actions": actions,
        "actors": info("actor", np.full(n, Actor.SUPERVISOR)).astype(np.int8),
        "iterations": np.full(n, iteration, dtype=np.int64),
        "episodes": np.full(n, index, dtype=np.int64),
        "steps": info("step", np.arange(n)).astype(np.int64),
        "rewards": np.asarray(episode.rewards, dtype=float),
        "terminated": np.asarray(episode.terminations, dtype=bool),
        "truncated": np.asarray(episode.truncations, dtype=bool),
    }

    def level(name: str) -> np.ndarray:
        return np.array([float(info(name, np.full(1, np.nan))[0]) if n else np.nan])

    episodes = {
        "final_observations": observations[n : n + 1],
        "iteration": np.array([iteration], dtype=np.int64),
        "index": np.array([index], dtype=np.int64),
        "purpose": np.array([int(Purpose.TRAIN)], dtype=np.int8),
        "seed": np.array([-1], dtype=np.int64),
        "length": np.array([length], dtype=np.int64),
        "return": np.array([float(np.sum(steps["rewards"]))]),
        **{name: level(name) for name in ("beta", "epsilon", "noise_trace")},
    }
    kept = {
        key.removeprefix("env_"): np.asarray(values)[:n]
        for key, values in infos.items()
        if key.startswith("env_") and np.asarray(values).ndim == 1
    }
    assert set(episodes) == set(EPISODE_FIELDS)
    rows = infos.get("row")
    return steps, episodes, kept, None if rows is None else np.asarray(rows)[:n].astype(np.int64)


def _in_exported_order(parts: list) -> tuple[dict, dict, dict]:
    """A dartil export's episodes joined, their steps put back in the exported rows'
    order (each step's ``row``): (steps, episodes, infos) for one ``Dataset.extend``."""
    rows = np.concatenate([part[3] for part in parts])
    order = np.argsort(rows, kind="stable")
    steps = {name: np.concatenate([part[0][name] for part in parts])[order] for name in parts[0][0]}
    episodes = {name: np.concatenate([part[1][name] for part in parts]) for name in parts[0][1]}
    shared = set.intersection(*(set(part[2]) for part in parts))
    infos = {key: np.concatenate([part[2][key] for part in parts])[order] for key in sorted(shared)}
    return steps, episodes, infos


def to_imitation(dataset: Any, path: str | os.PathLike, acts: str = "labels") -> Path:
    """Write ``dataset`` in ``imitation``'s trajectory layout to the directory ``path``.

    ``acts``: ``"labels"`` (default) stores the supervisor's intended actions as the
    trajectories' actions, so that ``imitation``'s behaviour cloning learns what DART
    learns; ``"actions"`` stores the executed ones. Each step's ``infos`` entry holds the
    other one (``label`` / ``action``), the ``actor``, and the env's kept ``info``
    entries. ``terminal`` is whether the episode's last step terminated (not truncated).
    The directory is written beside its target and renamed into place; an existing
    ``path`` is replaced only if it is an earlier export (else FileExistsError).
    """
    if acts not in ("labels", "actions"):
        raise ValueError(f"acts must be 'labels' or 'actions', got {acts!r}")
    datasets = import_extra("datasets", "imitation")
    if not dataset.n_episodes:
        raise ValueError("the dataset has no episodes to export")
    columns: dict[str, list] = {"obs": [], "acts": [], "infos": [], "terminal": [], "rews": []}
    for k, rows in enumerate(dataset.episode_rows()):
        steps = _episode_steps(dataset, rows, k)
        columns["obs"].append(steps["observations"])
        columns["acts"].append(steps[acts])
        other = "actions" if acts == "labels" else "labels"
        columns["infos"].append(
            [
                json.dumps(
                    {
                        other[:-1]: _plain(steps[other][t]),
                        "actor": int(steps["actors"][t]),
                        **{key: _plain(v[t]) for key, v in steps["infos"].items()},
                    }
                )
                for t in range(len(rows))
            ]
        )
        columns["terminal"].append(bool(len(rows) and steps["terminated"][-1]))
        columns["rews"].append(steps["rewards"].astype(np.float64))
    quiet = not datasets.utils.are_progress_bars_disabled()
    if quiet:
        datasets.disable_progress_bars()  # no bars from a library call
    try:
        _save_directory(datasets.Dataset.from_dict(columns), Path(path))
    finally:
        if quiet:
            datasets.enable_progress_bars()
    return Path(path)


def _save_directory(table, path: Path) -> None:
    """``table.save_to_disk`` beside ``path``, then renamed into place.

    An existing ``path`` is replaced only if it is an earlier export (a ``datasets``
    directory and nothing else); anything else is refused, naming it.
    """
    if path.exists() and not _is_export(path):
        raise FileExistsError(
            f"{path} exists and is not an earlier dataset export; give a new path "
            "(to_imitation replaces only a directory it wrote)"
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}."))
    old = None
    try:
        partial.chmod(default_mode(directory=True))  # (mkdtemp's is 0700)
        table.save_to_disk(str(partial))
        if path.exists():  # moved aside, not deleted, until the new one is in place
            old = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.old."))
            os.replace(path, old / path.name)
        os.replace(partial, path)
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        if old is not None and not path.exists():
            os.replace(old / path.name, path)  # put the earlier export back
        raise
    finally:
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)


def _is_export(path: Path) -> bool:
    """Whether ``path`` is a directory holding a ``datasets`` save and nothing else."""
    if not path.is_dir():
        return False
    names = {entry.name for entry in path.iterdir()}
    own = {"dataset_info.json", "state.json"}
    return "state.json" in names and all(
        name in own or (name.startswith("data-") and name.endswith(".arrow")) for name in names
    )


def _plain(value):
    """A numpy scalar or array as JSON-ready Python values."""
    value = np.asarray(value)
    return value.tolist() if value.ndim else value.item()
