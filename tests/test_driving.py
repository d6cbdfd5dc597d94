"""The driving simulator: dynamics, collisions, rendering, placement, planner, env."""

import math
import subprocess
import sys
from functools import partial
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import dartil
from dartil.envs.driving import DrivingEnv, PlannerSupervisor
from dartil.envs.driving.dynamics import bicycle_step
from dartil.envs.driving.geometry import rectangle_corners, rectangles_overlap
from dartil.envs.driving.render import EGO, Renderer
from dartil.envs.driving.scene import ROAD_WIDTH, car_corners, crashed, place_cars


def test_bicycle_steps_by_hand():
    state = np.array([0.0, 0.0, 0.0, 10.0, 0.0])
    once = bicycle_step(state, math.radians(30))
    yaw = 10 / 2.5 * math.tan(math.radians(30)) * 0.1  # 0.23094
    np.testing.assert_allclose(once, [1.0, 0.0, yaw, 10.0, 0.0], atol=1e-12)
    twice = bicycle_step(once, math.radians(30))
    np.testing.assert_allclose(
        twice, [1 + math.cos(yaw), math.sin(yaw), 2 * yaw, 10.0, 0.0], atol=1e-12
    )
    accelerating = bicycle_step(np.array([1.0, 2.0, math.pi / 2, 4.0, 2.0]), 0.0)
    np.testing.assert_allclose(accelerating, [1.0, 2.4, math.pi / 2, 4.2, 2.0], atol=1e-12)


def _box(x, y, heading_degrees, length, width):
    return rectangle_corners(x, y, np.radians(heading_degrees), length, width)


def test_collision_detection_at_angles():
    a = _box(0, 0, 0, 4, 2)  # x in [-2, 2], y in [-1, 1]
    assert rectangles_overlap(a, _box(4, 0, 0, 4, 2))  # sharing an edge: touching
    assert not rectangles_overlap(a, _box(4 + 1e-6, 0, 0, 4, 2))
    assert rectangles_overlap(a, _box(1, 1, 30, 4, 2))  # overlapping, rotated
    # A 45-degree square whose corner just touches a's right edge, then just misses it.
    side = math.sqrt(2)
    assert rectangles_overlap(a, _box(3, 0, 45, side, side))
    assert not rectangles_overlap(a, _box(3 + 1e-6, 0, 45, side, side))
    # Two parallel thin bars at 45 degrees: their bounding boxes overlap, they do not.
    bar = _box(0, 0, 45, 4, 1)
    assert not rectangles_overlap(bar, _box(1.5, -1.5, 45, 4, 1))
    assert rectangles_overlap(bar, _box(0.3, -0.3, 45, 4, 1))
    # Broadcasting: one against many.
    many = _box(np.array([0.0, 10.0]), np.array([0.0, 0.0]), np.array([0.3, 0.0]), 4, 2)
    assert rectangles_overlap(a, many).tolist() == [True, False]


def test_crash_rules():
    cars = np.array([[0.0, 0.0, 0.0, 10.0, 0.0], [20.0, 0.0, 0.0, 5.0, 0.0]])
    assert crashed(cars) == (False, None)
    cars[0, 1] = ROAD_WIDTH / 2 - 0.5  # the car's side pokes 0.5 m past the edge
    assert crashed(cars) == (True, "off road")
    cars[0, 1], cars[1, 0] = 0.0, 3.9
    assert crashed(cars) == (True, "collision")


def test_initial_placement_never_overlaps():
    rng = np.random.default_rng(0)
    for _ in range(200):
        heading = rng.uniform(-math.pi / 6, math.pi / 6)
        cars = place_cars(rng, 5, heading)
        corners = car_corners(cars)
        for i in range(6):
            for j in range(i + 1, 6):
                assert not rectangles_overlap(corners[i], corners[j])
        assert np.all(np.abs(corners[1:, :, 1]) <= ROAD_WIDTH / 2)
        np.testing.assert_array_equal(cars[1:, 2], 0.0)  # heading forward
        np.testing.assert_array_equal(cars[1:, 3], cars[0, 3] / 2)  # half the ego speed
        assert np.all(cars[1:, 0] > cars[0, 0])  # ahead


@pytest.mark.parametrize("heading", [0.0, 0.4, -0.5])
def test_images_are_centred_on_the_ego_car(heading):
    renderer = Renderer(size=300, pixels_per_meter=10.0)
    cars = np.array([[37.0, -2.5, heading, 10.0, 0.0]])
    rows, columns = np.nonzero(renderer.labels(cars) == EGO)
    assert abs(rows.mean() - 149.5) < 0.5 and abs(columns.mean() - 149.5) < 0.5
    # 4 m x 2 m at 10 px/m: about 800 pixels whatever the heading.
    assert abs(len(rows) - 800) < 40


def test_other_cars_appear_where_they_are():
    renderer = Renderer(size=100, pixels_per_meter=5.0)  # a 20 m view
    cars = np.array([[0.0, 0.0, 0.0, 10.0, 0.0], [6.0, 3.0, 0.0, 5.0, 0.0]])
    labels = renderer.labels(cars)
    rows, columns = np.nonzero((labels != EGO) & (labels >= 4))
    # 6 m right and 3 m up of the centre: column 49.5 + 30, row 49.5 - 15.
    assert abs(columns.mean() - 79.5) < 0.5 and abs(rows.mean() - 34.5) < 0.5


@pytest.mark.parametrize("mode", ["image", "state"])
def test_env_passes_check_env(mode):
    env = gym.make("dartil/Driving-v0", observation=mode, image_size=64, render_mode="rgb_array")
    check_env(env.unwrapped, skip_render_check=False)
    observation, _ = env.reset(seed=0)
    if mode == "image":
        assert observation.shape == (64, 64) and observation.dtype == np.uint8
    else:
        assert observation.shape == (30,) and observation.dtype == np.float32
    assert env.render().shape == (64, 64, 3)


def test_episode_rewards_termination_and_distance():
    env = DrivingEnv(image_size=32, n_cars=0)
    env.reset(seed=0)
    env.cars[0] = [0.0, 0.0, 0.0, 10.0, 0.0]
    for t in range(100):
        _, reward, terminated, truncated, info = env.step(2)  # straight
        assert reward == 1.0 and not terminated
        assert truncated == (t == 99)
    assert info["distance"] == pytest.approx(100.0)
    env.reset(seed=0)
    env.cars[0] = [0.0, 0.0, math.radians(30), 10.0, 0.0]
    for _ in range(19):  # off the road within 19 steps (and a regression fails, not hangs)
        _, reward, terminated, _, info = env.step(4)  # hard left, off the road
        if terminated:
            break
    assert terminated and reward == 0.0 and info["crash"] == "off road"


def test_initial_heading_is_uniform_in_plus_minus_30_degrees():
    env = DrivingEnv(image_size=16, observation="state")
    headings = []
    for seed in range(400):
        env.reset(seed=seed)
        headings.append(env.cars[0, 2])
    headings = np.degrees(headings)
    assert headings.min() >= -30 and headings.max() <= 30
    # Uniform on [-30, 30]: mean 0, standard deviation 60 / sqrt(12).
    assert abs(headings.mean()) < 5 * 17.32 / np.sqrt(400)
    assert abs(headings.std() - 17.32) < 2.0


def test_planner_avoids_a_car_straight_ahead():
    env = DrivingEnv(image_size=16, n_cars=1, observation="state")
    planner = PlannerSupervisor()

    def drive(choose) -> bool:
        env.reset(seed=0)
        env.cars[:] = [[0.0, 0.0, 0.0, 10.0, 0.0], [8.0, 0.0, 0.0, 5.0, 0.0]]
        for _ in range(40):
            _, _, terminated, _, info = env.step(choose())
            if terminated:
                return info["crash"] == "collision"
        return False

    assert drive(lambda: 2)  # going straight hits it
    assert not drive(lambda: planner.plan(env.cars))


def test_the_authors_planner_maximises_progress_and_avoids_crashes():
    """Their cost: 1e10 for a crash, else the forward progress after 5 one-step actions."""
    env = DrivingEnv(image_size=16, n_cars=1, observation="state")
    planner = PlannerSupervisor.authors()
    env.reset(seed=0)
    cars = np.array([[0.0, 0.0, 0.0, 10.0, 0.0], [200.0, 5.0, 0.0, 5.0, 0.0]])  # far away
    _, crash_step, cost = planner.costs(cars)
    assert (crash_step == 5).all()
    assert planner.plan(cars) == 2  # straight ahead goes furthest
    # Each sequence's cost is minus its progress: straight on is exactly 5 dt v.
    assert cost.min() == pytest.approx(-5 * 0.1 * 10.0)
    tilted = cars.copy()
    tilted[0, 2] = np.deg2rad(25)  # pointing 25 degrees off the road's axis
    assert planner.plan(tilted) in (0, 1)  # steers back: more progress along x
    blocked = cars.copy()
    blocked[1] = [6.0, 0.0, 0.0, 5.0, 0.0]  # a car just ahead
    _, crash_step, cost = planner.costs(blocked)
    assert (cost[crash_step < 5] >= 1e10 - 10).all() and (cost[crash_step == 5] < 0).all()
    assert crash_step[np.argmin(cost)] == 5
    with pytest.raises(ValueError, match="cost must be 'paper' or 'authors'"):
        PlannerSupervisor(cost="cheapest")
    from dartil.experiments.domains import DOMAINS

    setting = DOMAINS["driving"].setting(0, {"planner": "authors"})
    assert setting.supervisor.cost == "authors" and setting.supervisor.depth == 5
    with pytest.raises(ValueError, match="planner must be 'paper' or 'authors'"):
        DOMAINS["driving"].setting(0, {"planner": "theirs"})


def test_a_wider_road_moves_the_edges_for_the_env_the_image_and_the_planner():
    wide, usual = DrivingEnv(image_size=64, road_width=16.0), DrivingEnv(image_size=64)
    for env in (wide, usual):
        env.reset(seed=1)
        env.cars[0] = [0.0, 6.5, 0.0, 10.0, 0.0]  # 6.5 m from the centre line
    from dartil.envs.driving.scene import crashed

    assert crashed(wide.cars, wide.road_width) == (False, None)
    assert crashed(usual.cars, usual.road_width) == (True, "off road")
    road = lambda env: (env.renderer.labels(env.cars)[:, 0] != 0).sum()  # noqa: E731
    assert road(wide) > road(usual)  # more rows of road in the image
    assert np.abs(wide.cars[1:, 1]).max() <= 8.0  # the others are placed on the wide road
    planner = PlannerSupervisor()
    assert planner.act(None, [wide])[0] == planner.plan(wide.cars, 16.0)
    with pytest.raises(ValueError, match="road_width must be at least two car widths"):
        DrivingEnv(road_width=3.0)


def test_the_authors_point_mass_car_and_steering_noise():
    env = DrivingEnv(image_size=16, n_cars=0, observation="state", dynamics="point")
    headings = set()
    for seed in range(40):
        env.reset(seed=seed)
        headings.add(round(float(np.rad2deg(env.cars[0, 2]))))
    assert headings == {-30, -15, 0, 15, 30}  # their five initial headings
    env.cars[0] = [0.0, 0.0, 0.0, 10.0, 0.0]
    env.step(4)  # +30 degrees of steering: the heading turns 15, then the car moves
    heading = np.deg2rad(15.0)
    np.testing.assert_allclose(env.cars[0, :3], [np.cos(heading), np.sin(heading), heading])
    noisy = DrivingEnv(image_size=16, n_cars=0, observation="state", steering_noise=3.0)
    turns = []
    for seed in range(200):
        noisy.reset(seed=seed)
        noisy.cars[0] = [0.0, 0.0, 0.0, 10.0, 0.0]
        noisy.step(2)  # straight: no noise
        assert noisy.cars[0, 2] == 0.0
        noisy.step(3)
        turns.append(noisy.cars[0, 2])
    # The wheel angle is 15 + N(0, 3) degrees: the turn's spread is 3 degrees through
    # the bicycle's tan; within 5 standard errors of it for 200 draws.
    from dartil.envs.driving.dynamics import DT, WHEELBASE

    wheel = np.rad2deg(np.arctan(np.array(turns) * WHEELBASE / (10.0 * DT)))
    assert abs(np.std(wheel) - 3.0) < 5 * 3.0 / np.sqrt(2 * 200)
    assert abs(np.mean(wheel) - 15.0) < 5 * 3.0 / np.sqrt(200)
    with pytest.raises(ValueError, match="dynamics must be one of"):
        DrivingEnv(dynamics="hovercraft")
    with pytest.raises(ValueError, match="steering_noise must be >= 0"):
        DrivingEnv(steering_noise=-1.0)


def test_planner_is_deterministic_and_uses_privileged_state():
    env = DrivingEnv(image_size=16)
    env.reset(seed=5)
    planner = PlannerSupervisor()
    first = planner.act(None, [env, env])
    assert first.tolist() == planner.act(None, [env, env]).tolist()
    assert first[0] == first[1] and 0 <= first[0] < 5
    # No observation given: the action follows the env's own state, the cars. A car 8 m
    # straight ahead makes it steer; the same car 80 m ahead leaves it going straight (2).
    one = DrivingEnv(image_size=16, n_cars=1)
    one.reset(seed=0)
    one.cars[:] = [[0.0, 0.0, 0.0, 10.0, 0.0], [8.0, 0.0, 0.0, 5.0, 0.0]]
    assert planner.act(None, [one])[0] != 2
    one.cars[1, 0] = 80.0
    assert planner.act(None, [one])[0] == 2


def test_driving_plugs_into_train_with_the_cnn():
    pytest.importorskip("torch")
    from dartil.learners import CNNClassifier

    make = partial(gym.make, "dartil/Driving-v0", image_size=24, pixels_per_meter=1.0)
    run = dartil.train(
        make,
        PlannerSupervisor(depth=2, hold=4),
        CNNClassifier(epochs=2),
        dartil.DART(0.5, estimation_rollouts=2),
        iterations=1,
        batch_size=2,
        eval_rollouts=2,
    )
    assert run.data.observations.dtype == np.uint8
    assert run.data.observations.shape[1:] == (24, 24)
    assert run.history[-1].demonstrations == 3
    assert 0 <= run.history[-1].surrogate_loss_rate <= 1


def test_render_cli_writes_a_gif(tmp_path):
    out = tmp_path / "rollout.gif"
    dartil_script = str(Path(sys.executable).with_name("dartil"))
    result = subprocess.run(
        [dartil_script, "render", "driving", "--out", str(out), "--steps", "5"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    assert out.read_bytes()[:6] in (b"GIF89a", b"GIF87a")
    from PIL import Image

    assert result.stdout.startswith("5 steps")
    with Image.open(out) as gif:
        # Six frames (reset and five steps); the GIF writer merges identical neighbours
        # into one longer frame, so the total duration counts them all.
        durations = []
        for index in range(gif.n_frames):
            gif.seek(index)
            durations.append(gif.info["duration"])
        assert sum(durations) == 6 * 100 and gif.size == (300, 300)


@pytest.mark.slow
def test_planner_drives_at_least_as_far_as_the_papers_supervisor():
    env = DrivingEnv(observation="state")
    planner = PlannerSupervisor()
    steps = []
    for seed in range(30):
        env.reset(seed=seed)
        survived = 0
        while True:
            _, reward, terminated, truncated, _ = env.step(planner.plan(env.cars))
            survived += reward
            if terminated or truncated:
                break
        steps.append(survived)
    assert np.mean(steps) >= 70


def test_planner_prediction_of_other_cars_matches_the_dynamics():
    from dartil.envs.driving.planner import _straight_ahead

    cars = np.array([[3.0, 1.0, 0.2, 5.0, 1.5], [10.0, -2.0, 0.0, 5.0, 0.0]])
    predicted, state = _straight_ahead(cars, 12), cars
    for s in range(12):
        state = bicycle_step(state, 0.0)
        np.testing.assert_allclose(predicted[s], state, atol=1e-9)


@pytest.mark.parametrize(
    ("seed", "dynamics"), [(0, "bicycle"), (3, "bicycle"), (11, "bicycle"), (3, "point")]
)
def test_planner_crash_steps_match_a_brute_force_simulation(seed, dynamics):
    """Every searched sequence, simulated step by step with the env's own dynamics and
    crash rule (the text's bicycle, or the authors' point mass)."""
    import itertools

    from dartil.envs.driving.dynamics import DYNAMICS
    from dartil.envs.driving.scene import STEERING

    env = DrivingEnv(image_size=16, observation="state", dynamics=dynamics)
    env.reset(seed=seed)
    planner = PlannerSupervisor(depth=3, hold=5)
    for _ in range(25):  # drive into traffic first
        env.step(planner.act(None, [env])[0])
    start = env.cars.copy()
    _, crash_steps, _ = planner.costs(start, dynamics=dynamics)
    for index, sequence in enumerate(itertools.product(range(5), repeat=3)):
        cars, expected = start.copy(), 15
        for step, action in enumerate(np.repeat(sequence, 5)):
            steering = np.zeros(len(cars))
            steering[0] = STEERING[action]
            cars = DYNAMICS[dynamics](cars, steering)
            if crashed(cars)[0]:
                expected = step
                break
        assert crash_steps[index] == expected, sequence
