"""vision_mscp.viz: retrieval, the SCP-chain rollout, rerun recordings, figures, value maps and the CLI."""

from __future__ import annotations

import argparse
import os
import subprocess
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from vision_mscp.commands.viz import register
from vision_mscp.errors import UserError
from vision_mscp.viz import figures, rerun_log
from vision_mscp.viz.retrieval import PCA, latents_of_targets, nearest_neighbours, to_numpy
from vision_mscp.viz.rollout import EnvTransition, SCPChainTransition, reference_cloud, rollout
from vision_mscp.viz.worlds import MazeWorld, MujocoWorld, dataset_candidates, make_world, parse_cell

MAZE_ID = "vision_mscp/ProcgenMaze-v0"
SLOW_RGB = np.array(rerun_log.SLOW_RGB)


def rrd_entity_rows(path: str | os.PathLike) -> tuple[dict[str, int], int]:
    """Read an .rrd with rerun's reader: ``({entity path: rows logged}, number of blueprint stores)``."""
    from rerun.chunk import RrdReader

    try:
        reader = RrdReader(str(path))
        rows: Counter[str] = Counter()
        for chunk in reader.stream().to_chunks():
            rows[chunk.entity_path] += chunk.num_rows
        return dict(rows), len(reader.blueprints())
    except (OSError, ValueError, RuntimeError) as exc:
        raise UserError(f"{path}: not a readable .rrd file ({exc})") from None



pytestmark = pytest.mark.usefixtures("one_torch_thread")  # shared cores: see conftest.py


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A 3-step pretraining run on a 4-episode maze dataset (levels 0 and 1): (run dir, dataset dir)."""
    from data_tools.collect import CollectConfig, collect
    from vision_mscp.config import load_config
    from vision_mscp.training.pretrain import pretrain

    root = tmp_path_factory.mktemp("viz")
    ds, run = root / "ds", root / "run"
    collect(CollectConfig(env=MAZE_ID, levels=2, episodes=4, max_steps=60), ds, fmt="dataset")
    cfg = load_config(Path(__file__).parents[1] / "configs" / "tiny_cpu.yaml", [
        "train.steps=3", f"data.path={ds}", "train.checkpoint_every=3", "train.log_every=1",
        "network.value_hidden_dims=[32]", "network.scp_hidden_dims=[32]", "network.encoder_proj_dim=32",
    ])
    pretrain(cfg, run, progress=False)
    return run, ds


@pytest.fixture(scope="module")
def agent(tiny_run):
    from vision_mscp.training.pretrain import load_pretrained

    return load_pretrained(tiny_run[0])[0]


class OracleMazeAgent:
    """A stand-in for MSCPAgent built from ground truth: phi([x ; s]) is a fixed random code of x's cell,
    V(s, g) = -maze distance, the slow/fast SCP predict the code of the cell h / 1 moves ahead on the
    shortest path."""

    def __init__(self, world: MazeWorld, horizon: int = 3, dim: int = 10, stay: bool = False):
        self.level, self.horizon, self.stay = world.level, horizon, stay
        cells = world.candidates.positions.astype(int)
        self.cell_of = {f.tobytes(): tuple(c) for f, c in zip(world.candidates.frames, cells.tolist(), strict=True)}
        self.index = {tuple(c): i for i, c in enumerate(cells.tolist())}
        codes = np.random.default_rng(0).standard_normal((len(cells), dim))
        self.codes = codes / np.linalg.norm(codes, axis=1, keepdims=True) * np.sqrt(dim)

    def cells(self, frames):
        return [self.cell_of[np.ascontiguousarray(f).tobytes()] for f in np.asarray(frames)]

    def code(self, cell):
        return self.codes[self.index[tuple(cell)]]

    def ahead(self, cell, goal, k):
        for _ in range(k):
            if cell == goal:
                break
            cell = self.level.next_cell(cell, self.level.shortest_path_action(cell, goal))
        return cell

    def goal_rep(self, g, s):
        return np.stack([self.code(c) for c in self.cells(g)])

    def value(self, s, g):
        return np.array([-self.level.distance(a, b) for a, b in zip(self.cells(s), self.cells(g), strict=True)], float)

    def plan(self, s, g, which="slow", temperature=0.0):
        k = self.horizon if which == "slow" else 1
        pairs = zip(self.cells(s), self.cells(g), strict=True)
        return np.stack([self.code(a if self.stay else self.ahead(a, b, k)) for a, b in pairs])


def run_cli(argv):
    parser = argparse.ArgumentParser(prog="vision-mscp")
    register(parser.add_subparsers())
    args = parser.parse_args(argv)
    return args.func(args)


def magenta_fraction(img: np.ndarray, box) -> float:
    x0, y0, x1, y1 = (int(round(v)) for v in box)
    patch = img[y0 + 1 : y1 - 1, x0 + 1 : x1 - 1, :3].astype(int)
    return float((np.abs(patch - SLOW_RGB).max(axis=-1) < 40).mean())


def read_png(path) -> np.ndarray:
    return cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


# ------------------------------------------------------------------------------------------ retrieval


def test_nearest_neighbours_match_brute_force():
    rng = np.random.default_rng(1)
    keys, queries = rng.standard_normal((40, 10)), rng.standard_normal((5, 10))
    idx, dist = nearest_neighbours(queries, keys, k=4)
    for q, i, d in zip(queries, idx, dist, strict=True):
        full = np.linalg.norm(keys - q, axis=1)
        assert i.tolist() == np.argsort(full)[:4].tolist()
        np.testing.assert_allclose(d, np.sort(full)[:4], atol=1e-9)
    assert nearest_neighbours(queries[0], keys[:2], k=5)[0].shape == (1, 2)  # k capped at the keys


def test_pca_finds_the_principal_subspace():
    rng = np.random.default_rng(2)
    basis = np.linalg.qr(rng.standard_normal((10, 3)))[0].T  # 3 orthonormal directions in R^10
    x = (rng.standard_normal((500, 3)) * [5.0, 2.0, 1.0]) @ basis + 0.01 * rng.standard_normal((500, 10)) + 3.0
    pca = PCA.fit(x, 3)
    np.testing.assert_allclose(np.linalg.svd(pca.components @ basis.T, compute_uv=False), 1.0, atol=1e-3)
    assert np.all(np.diff(pca.explained_variance_ratio) < 0) and pca.explained_variance_ratio.sum() > 0.99
    np.testing.assert_allclose(pca.transform(x).mean(axis=0), 0.0, atol=1e-9)
    np.testing.assert_allclose(pca.components @ pca.components.T, np.eye(3), atol=1e-9)


def test_parse_cell_and_world_errors():
    assert parse_cell("3,5") == (3, 5) and parse_cell(" (3, 5) ") == (3, 5) and parse_cell(None) is None
    with pytest.raises(UserError, match="ROW,COL"):
        parse_cell("3")
    with pytest.raises(UserError, match="not a free cell"):
        make_world(MAZE_ID, level=0, goal=(0, 0))
    with pytest.raises(UserError, match="--level"):
        make_world(MAZE_ID)
    with pytest.raises(UserError, match="not one of our environments"):
        make_world("CartPole-v1")
    assert rerun_log.parse_episodes("0-2,5", 6) == [0, 1, 2, 5]
    with pytest.raises(UserError, match="out of range"):
        rerun_log.parse_episodes("7", 6)


# ------------------------------------------------------------------------------------------ rollouts


def test_scp_chain_with_an_oracle_planner_walks_the_shortest_path():
    world = MazeWorld(0)
    oracle = OracleMazeAgent(world, horizon=3)
    ro = rollout(oracle, world, max_steps=40, k=2)
    d0 = world.level.distance(world.start_cell, world.goal_cell)
    dist = ro.series("true_distance")
    assert ro.stop_reason == "goal" and len(ro) == -(-d0 // 3) + 1
    np.testing.assert_array_equal(dist, [max(d0 - 3 * t, 0) for t in range(len(ro))])
    for r in ro.records[:-1]:
        here, goal = tuple(r.position.astype(int)), world.goal_cell
        assert tuple(r.slow.position.astype(int)) == oracle.ahead(here, goal, 3)
        assert tuple(r.fast.position.astype(int)) == oracle.ahead(here, goal, 1)
        assert r.slow.neighbours.latent_distances[0] == pytest.approx(0.0, abs=1e-6)
        assert r.value_goal == -r.true_distance and r.value_subgoal == -min(3, r.true_distance)
        # r_f = -||phi([s_{t+1} ; s_t]) - fast prediction||: the chain moved 3 cells, the fast SCP predicted 1
        expected = -np.linalg.norm(oracle.code(oracle.ahead(here, goal, 3)) - oracle.code(oracle.ahead(here, goal, 1)))
        assert r.r_fast == pytest.approx(expected)
    assert np.isnan(ro.records[-1].r_fast)


def test_scp_chain_stops_when_the_planner_stays_put():
    world = MazeWorld(0)
    ro = rollout(OracleMazeAgent(world, stay=True), world, max_steps=10)
    assert ro.stop_reason.startswith("loop") and len(ro) == 2
    np.testing.assert_array_equal(ro.positions[0], ro.positions[1])


def test_env_transition_steps_the_real_env_with_a_policy():
    world = MazeWorld(1)
    env = world.make_env()
    transition = EnvTransition(world, lambda frame, goal, record: env.oracle_action(), env=env)
    ro = rollout(OracleMazeAgent(world), world, transition, max_steps=100)
    d0 = world.level.distance(world.start_cell, world.goal_cell)
    assert ro.stop_reason == "goal" and ro.mode == "policy" and len(ro) == d0 + 1
    np.testing.assert_array_equal(ro.series("true_distance"), np.arange(d0, -1, -1))
    for r in ro.records:  # each frame is the env's frame of the true cell
        np.testing.assert_array_equal(r.frame, world.level.render_agent_at(r.position.astype(int)))


def test_rollout_retrieves_the_nearest_states_of_a_real_agent(agent, tiny_run):
    world = MazeWorld(1)
    ro = rollout(agent, world, max_steps=3, k=3)
    assert isinstance(ro.mode, str) and len(ro) >= 2
    cands = world.candidates
    for r in ro.records:
        keys = to_numpy(agent.goal_rep(cands.frames, np.repeat(r.frame[None], len(cands), 0)))
        for which in ("slow", "fast"):
            w = to_numpy(agent.plan(r.frame[None], world.goal_frame[None], which=which))[0]
            np.testing.assert_allclose(getattr(r, which).latent, w, atol=1e-5)
            d = np.linalg.norm(keys - w, axis=1)
            nb = getattr(r, which).neighbours
            np.testing.assert_allclose(nb.latent_distances, np.sort(d)[:3], atol=1e-4)
            np.testing.assert_array_equal(nb.positions, cands.positions[nb.indices])
        assert r.chain_index == r.slow.neighbours.indices[0]
        assert r.value_goal == pytest.approx(float(agent.value(r.frame[None], world.goal_frame[None])[0]), abs=1e-5)
    for prev, nxt in zip(ro.records, ro.records[1:], strict=False):  # the chain teleports to the slow neighbour
        np.testing.assert_array_equal(nxt.position, prev.slow.position)

    from vision_mscp.data import open_dataset

    ds = open_dataset(tiny_run[1])
    src = dataset_candidates(ds, world)
    level_ids, cells = ds.sidecar("level_id"), ds.sidecar("agent_cell")
    assert (level_ids[src.source_indices] == 1).all() and len(src) == int((level_ids == 1).sum())
    np.testing.assert_array_equal(src.positions, cells[src.source_indices])
    ro2 = rollout(agent, world, source=src, max_steps=1, k=2)
    nb = ro2.records[0].slow.neighbours
    keys = latents_of_targets(agent, src.frames, world.start_frame)
    assert nb.indices[0] == int(np.argmin(np.linalg.norm(keys - ro2.records[0].slow.latent, axis=1)))


# ------------------------------------------------------------------------------------------ rerun


def test_log_rollout_logs_the_expected_entities(tmp_path):
    world = MazeWorld(0)
    oracle = OracleMazeAgent(world)
    ro = rollout(oracle, world, max_steps=5, k=2)
    cloud = reference_cloud(oracle, world, None, n_pairs=200)
    pca = PCA.fit(cloud.latents)
    rec = rerun_log.new_recording("vision_mscp_test")
    mem = rec.memory_recording()
    rec.send_blueprint(rerun_log.rollout_blueprint(2, has_map=False))
    rerun_log.log_rollout(rec, ro, pca, cloud, rerun_log.summary_markdown(ro, pca, cloud))
    assert mem.num_msgs() > 0
    path = tmp_path / "mem.rrd"
    path.write_bytes(mem.drain_as_bytes())
    rows, blueprints = rrd_entity_rows(path)
    n = len(ro)
    assert blueprints == 1 and cloud.source == "level"
    expected = {
        "/frames/observation": n, "/frames/goal": 1, "/frames/observation/goal": 1,
        "/frames/observation/slow_subgoal": n, "/frames/observation/path": n,
        "/slow/neighbour_0": n, "/slow/neighbour_1": n, "/fast/neighbour_1/marker": n,
        "/pca/dataset": 1, "/pca/slow/prediction": n, "/pca/slow/path": n, "/pca/goal_latent": n,
        "/series/value/v_s_g": n + 1,  # + the static SeriesLines style
        "/series/r_f": n - 1 + 1,  # no r_f on the last step
        "/series/true_distance": n + 1, "/info/summary": 1,
    }
    for entity, count in expected.items():
        assert rows.get(entity) == count, entity
    assert "/slow/neighbour_2" not in rows and not any(e.startswith("/map") for e in rows)


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # the deliberately truncated copy
def test_viz_cli_writes_rrd_png_and_mp4(tiny_run, tmp_path):
    run, _ = tiny_run
    out, png, mp4 = tmp_path / "v.rrd", tmp_path / "v.png", tmp_path / "v.mp4"
    assert run_cli(["viz", "--run", str(run), "--env", MAZE_ID, "--level", "1", "--max-steps", "3",
                    "--pca-points", "64", "-k", "2", "--out", str(out), "--png", str(png), "--mp4", str(mp4)]) == 0
    rows, blueprints = rrd_entity_rows(out)
    n = rows["/frames/observation"]
    assert blueprints == 1 and 2 <= n <= 4
    verify = [rerun_log.rerun_cli_path(), "rrd", "verify"]  # the pinned rerun's own verifier
    assert subprocess.run([*verify, str(out)], capture_output=True, timeout=60).returncode == 0
    cut = tmp_path / "cut.rrd"
    cut.write_bytes(out.read_bytes()[: out.stat().st_size // 2])
    with pytest.raises(UserError, match="not a readable"):
        rrd_entity_rows(cut)
    assert subprocess.run([*verify, str(cut)], capture_output=True, timeout=60).returncode != 0
    cut.unlink()
    assert rows["/slow/neighbour_1"] == n and rows["/pca/dataset"] == 1 and rows["/series/value/v_s_w"] == n + 1
    img = read_png(png)
    assert img.shape == (950, 1500, 3) and img.std() > 20 and len(np.unique(img.reshape(-1, 3), axis=0)) > 50
    cap = cv2.VideoCapture(str(mp4))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    assert len(frames) == n and frames[0].shape == (44 + 256 + 22, 4 * 262 + 6, 3) and frames[0].std() > 20
    assert not list(tmp_path.glob(".tmp-*"))  # written atomically, no leftovers


def test_viz_cli_on_a_mujoco_maze_logs_the_map(tiny_run, tmp_path):
    out = tmp_path / "m.rrd"
    assert run_cli(["viz", "--run", str(tiny_run[0]), "--env", "vision_mscp/PointMaze-UMaze-v0", "--grid", "1",
                    "--max-steps", "2", "--pca-points", "32", "-k", "1", "--out", str(out)]) == 0
    rows, _ = rrd_entity_rows(out)
    n = rows["/frames/observation"]
    assert rows["/map/walls"] == 1 and rows["/map/agent"] == n and rows["/slow/neighbour_0/marker"] == n
    assert "/frames/observation/slow_subgoal" not in rows  # the camera moves: no cell boxes on the frame


class PixelMeanModel:
    """A trivial LatentModel: phi([g ; s]) = per-channel means of g and s (padded to 10 numbers)."""

    def goal_rep(self, g, s):
        m = np.concatenate([np.asarray(g, float).mean(axis=(1, 2)), np.asarray(s, float).mean(axis=(1, 2))], axis=1)
        return np.pad(m, ((0, 0), (0, 4)))


def test_mujoco_world_ground_truth(tmp_path):
    from data_tools.collect import CollectConfig, collect
    from vision_mscp.data import open_dataset
    from vision_mscp.viz.worlds import DatasetTruth

    world = MujocoWorld("vision_mscp/PointMaze-UMaze-v0", grid=2)
    assert world.reached(world.goal_position) and world.true_distance(world.goal_position[None])[0] == 0
    c = world.candidates
    assert len(c) == 7 * 4 + 2  # a 2x2 lattice in each of the 7 free cells, plus the start and goal centres
    start_d = world.true_distance(world.start_position[None])[0]
    assert start_d == 6 * world.maze.unit  # UMaze: (1, 1) to (3, 1) is 6 cells around the wall
    assert world.wall_blind_distance(world.start_position[None])[0] == pytest.approx(2 * world.maze.unit)
    np.testing.assert_array_equal(world.frame_shape, (64, 64, 3))

    collect(CollectConfig(env=world.env_id, episodes=2, max_steps=15), tmp_path / "ds", fmt="dataset")
    ds = open_dataset(tmp_path / "ds")
    truth = DatasetTruth(ds, world)
    idx = np.arange(ds.num_frames)
    np.testing.assert_array_equal(truth.positions(idx), ds.sidecar("agent_xy"))
    assert truth.in_world(idx).all()  # same layout: distances to this world's goal mean something
    np.testing.assert_allclose(truth.distance_to_goal(idx), world.true_distance(ds.sidecar("agent_xy")))
    cloud = reference_cloud(PixelMeanModel(), world, ds, n_pairs=50)
    assert cloud.source == "dataset" and cloud.colour_label.startswith("true distance")
    assert np.isfinite(cloud.colour).all() and cloud.latents.shape == (50, 10)
    world.close()


def test_viz_dataset_logs_every_frame_and_the_sidecar(tiny_run, tmp_path):
    out = tmp_path / "d.rrd"
    assert run_cli(["viz-dataset", str(tiny_run[1]), "--out", str(out), "--episodes", "1-2"]) == 0
    rows, blueprints = rrd_entity_rows(out)
    assert blueprints == 1
    assert rows["/frame"] == 122 and rows["/frame/agent_cell"] == 122 and rows["/episodes"] == 2
    assert rows["/sidecar/agent_cell"] == 122 + 1 and rows["/sidecar/level_id"] == 122 + 1


def test_serve_runs_the_localhost_viewer_on_the_written_file(tiny_run, tmp_path, monkeypatch):
    calls = []

    def fake_serve(path, web_port, grpc_port):
        calls.append((Path(path), Path(path).exists(), web_port, grpc_port))
        return 0

    monkeypatch.setattr(rerun_log, "serve_rrd", fake_serve)
    assert run_cli(["viz-dataset", str(tiny_run[1]), "--serve", "--episodes", "0", "--web-port", "9123"]) == 0
    (path, existed, web, grpc), = calls
    assert existed and web == 9123 and grpc == 9876 and not path.exists()  # a temporary file, removed after

    class FakeProc:
        def __init__(self, cmd):
            self.cmd, self.terminated = cmd, False

        def wait(self, timeout=None):
            if not self.terminated:
                raise KeyboardInterrupt
            return 0

        def poll(self):
            return None if not self.terminated else 0

        def terminate(self):
            self.terminated = True

    procs = []
    monkeypatch.undo()
    code = rerun_log.serve_rrd(tmp_path / "x.rrd", 9001, 9002, popen=lambda cmd: procs.append(FakeProc(cmd)) or procs[-1],
                               announce=lambda msg: None)
    cmd = procs[0].cmd
    assert code == 0 and procs[0].terminated
    assert cmd[cmd.index("--bind") + 1] == "127.0.0.1" and cmd[-1] == str(tmp_path / "x.rrd") and "--serve-web" in cmd
    assert "127.0.0.1:9001" in rerun_log.viewer_url(9001, 9002)


# ------------------------------------------------------------------------------------------ figures


def test_summary_figure_marks_the_cells_the_retrieval_chose(agent, tmp_path):
    world = MazeWorld(1)
    torch.manual_seed(0)
    ro = rollout(agent, world, max_steps=6, k=1, temperature=1.0)  # sampled subgoals: more distinct cells
    cands = world.candidates
    chosen = set()
    for r in ro.records:  # the slow SCP's nearest level state, retrieved independently
        keys = to_numpy(agent.goal_rep(cands.frames, np.repeat(r.frame[None], len(cands), 0)))
        chosen.add(tuple(cands.positions[int(np.argmin(np.linalg.norm(keys - r.slow.latent, axis=1)))]))
    info = figures.summary_figure(ro, tmp_path / "s.png")
    img = read_png(info.path)
    assert img.shape == (info.height, info.width, 3) == (950, 1500, 3)
    assert set(info.subgoal_boxes) == chosen
    # the start ring and goal star are drawn over their cells; compare the other cells
    chosen -= {tuple(world.start_position), tuple(world.goal_position)}
    tile = info.map_pixel(np.array([[0.0, 1.0]]))[0] - info.map_pixel(np.array([[0.0, 0.0]]))[0]
    half = 0.3 * abs(tile[0])
    marked = set()
    for p in cands.positions:
        if tuple(p) in (tuple(world.start_position), tuple(world.goal_position)):
            continue
        cx, cy = info.map_pixel(p[None])[0]
        if magenta_fraction(img, (cx - half, cy - half, cx + half, cy + half)) > 0.5:
            marked.add(tuple(p))
    assert len(chosen) >= 2 and marked == chosen  # exactly the retrieved cells carry a subgoal marker
    for key, box in info.subgoal_boxes.items():
        np.testing.assert_allclose(info.map_pixel(np.array([key]))[0], [(box[0] + box[2]) / 2, (box[1] + box[3]) / 2],
                                   atol=1.0)


def test_value_map_of_an_oracle_value_is_monotone_along_shortest_paths(tmp_path):
    world = MazeWorld(0)
    lv = world.level
    by_frame = {f.tobytes(): tuple(c) for f, c in zip(world.candidates.frames, lv.free_cells().tolist(), strict=True)}
    goal = by_frame[world.goal_frame.tobytes()]

    def oracle_value(frames, goal_frame):  # minus the BFS distance of each frame's cell to the goal frame's cell
        g = by_frame[goal_frame.tobytes()]
        return np.array([-lv.distance(by_frame[f.tobytes()], g) for f in frames], dtype=float)

    vmap = figures.value_map(world, oracle_value)
    assert np.isnan(vmap.values[lv.walls]).all() and np.isfinite(vmap.values[~lv.walls]).all()
    assert vmap.spearman == pytest.approx(1.0) and vmap.spearman_wall_blind < 0.95
    for start in lv.dead_end_cells().tolist():  # walk every dead end's shortest path to the goal
        cell, values = tuple(start), []
        while True:
            values.append(vmap.values[cell])
            if cell == goal:
                break
            cell = lv.next_cell(cell, lv.shortest_path_action(cell, goal))
        assert np.all(np.diff(values) > 0), start
    out = figures.value_map_figure(world, vmap, tmp_path / "vm.png")
    img = read_png(out.path)
    assert img.shape == (560, 1200, 3) and img.std() > 20


def test_value_map_cli(tiny_run, agent, tmp_path, capsys):
    """The command draws the run's own V on the level and goal it was given: the same figure and Spearman
    as a value map made here from the loaded agent (and not those of another goal)."""
    png = tmp_path / "vm.png"
    assert run_cli(["value-map", "--run", str(tiny_run[0]), "--env", MAZE_ID, "--level", "9", "--goal", "6,6",
                    "--png", str(png)]) == 0
    printed = capsys.readouterr().out
    world = make_world(MAZE_ID, 9, frame_size=agent.obs_shape[0], goal=(6, 6), distribution_mode="easy")
    vmap = figures.value_map_figure(world, figures.value_map(world, figures.agent_value_fn(agent)), tmp_path / "d.png")
    assert f"Spearman(V, -true distance) = {vmap.spearman:.3f}" in printed
    img = read_png(png)
    assert img.shape == (560, 1200, 3) and np.array_equal(img, read_png(vmap.path))
    other = make_world(MAZE_ID, 9, frame_size=agent.obs_shape[0], distribution_mode="easy")  # its default goal
    assert tuple(other.goal_cell) != (6, 6)
    figures.value_map_figure(other, figures.value_map(other, figures.agent_value_fn(agent)), tmp_path / "o.png")
    assert not np.array_equal(img, read_png(tmp_path / "o.png"))
    with pytest.raises(UserError, match="not a free cell"):
        run_cli(["value-map", "--run", str(tiny_run[0]), "--env", MAZE_ID, "--level", "9", "--goal", "0,0",
                 "--png", str(png)])


def test_chain_transition_is_the_default(agent):
    world = MazeWorld(9)
    t = SCPChainTransition(world)
    frame, pos = t.reset()
    np.testing.assert_array_equal(frame, world.start_frame)
    ro = rollout(agent, world, max_steps=1)
    assert ro.mode == "scp-chain" and ro.neighbour_source == "level"


def test_viz_rolls_out_an_online_runs_policy(tmp_path, capsys):
    """An online run's policy steps the real env (not the SCP chain) and the figure is written."""
    from data_tools.collect import CollectConfig, collect
    from vision_mscp.cli import main
    from vision_mscp.config import load_config
    from vision_mscp.training.online import build_online_config, online
    from vision_mscp.training.pretrain import pretrain

    root = Path(__file__).resolve().parents[1]
    collect(CollectConfig(env="vision_mscp/ProcgenMaze-v0", levels=2, episodes=3, max_steps=20, frame_size=16,
                          distribution="small"), tmp_path / "ds", fmt="dataset", progress=False)
    small = ["network.pixel_encoder=impala_small", "network.encoder_proj_dim=16", "network.value_hidden_dims=[16]",
             "network.scp_hidden_dims=[16]", "network.policy_hidden_dims=[16]", "train.batch_size=8",
             "train.device=cpu", "train.checkpoint_every=100"]
    pretrain(load_config(root / "configs/tiny_cpu.yaml", [*small, f"data.path={tmp_path / 'ds'}", "train.steps=2"]),
             tmp_path / "pre", progress=False)
    cfg = build_online_config(root / "configs/online_procgen_maze_cpu.yaml", tmp_path / "pre", [
        "online.num_envs=2", "online.num_levels=2", "online.distribution_mode=small", "online.max_episode_steps=6",
        "online.env_steps=8", "online.warmup_steps=2", "online.batch_size=4", "online.replay_capacity=64",
        "online.eval_every=0", "online.eval_episodes=1", "train.device=cpu", "train.cpu_bf16=false"])
    online(cfg, tmp_path / "on", pretrained=tmp_path / "pre", progress=False)
    png = tmp_path / "policy.png"
    assert main(["viz", "--run", str(tmp_path / "on"), "--env", "vision_mscp/ProcgenMaze-v0", "--level", "0",
                 "--png", str(png), "--max-steps", "4"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("policy:") and "scp-chain" not in out
    # the same rollout by hand: the run's policy, greedy, in the real env from the level's start
    from vision_mscp.training.online import load_online

    policy, _ = load_online(tmp_path / "on")
    world = make_world("vision_mscp/ProcgenMaze-v0", 0, frame_size=16, distribution_mode="small")
    env = world.make_env()
    obs, info = env.reset(seed=0, options=world.env_reset_options())
    distances = [float(world.true_distance(world.position_from_info(info)[None])[0])]
    for _ in range(4):
        if distances[-1] == 0:
            break
        obs, _, term, trunc, info = env.step(policy.act(obs["image"][None], world.goal_frame[None], temperature=0.0)[0])
        distances.append(float(world.true_distance(world.position_from_info(info)[None])[0]))
        if term or trunc:
            break
    states = int(out.split(":")[1].split("states")[0])
    printed = out.split("true distance ")[1].split("\n")[0]
    assert (states, printed) == (len(distances), f"{distances[0]:g} -> {distances[-1]:g}"), out
    img = read_png(png)  # the summary figure of that rollout
    assert img.shape == (950, 1500, 3) and img.std() > 20
