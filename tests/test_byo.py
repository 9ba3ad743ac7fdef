"""Bring your own env and policy: capsviz records a loop it did not write, on an env it did not write.

The env is gymnasium's own ``Reacher-v5`` / ``InvertedPendulum-v5`` (MuJoCo, from the gymnasium wheel), the
policy a small ``TokenModel`` from ``tests/byo_factories.py``. What is recorded must match the env's own
MuJoCo data: every body's pose at every step, the meshes of every visible geom, and the ghost path of each
executed chunk (rolled out in scratch data) must be where the env really went.
"""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import torch

import capsviz
from capsviz.caps import preset
from capsviz.policy.tokenizer import ActionTokenizer
from capsviz.sim import GHOST_HORIZON, load_mjcf, model_hash
from capsviz.sim.meshes import geom_mesh, visible_geoms
from capsviz.trace.rrd import read_episode, read_run

import byo_factories

REPO = Path(__file__).resolve().parents[1]
ENV = os.environ | {"PYTHONPATH": os.pathsep.join([str(REPO / "tests"), str(REPO)])}


def run_reacher(out: Path, *, signals=None, steps: int = 50) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """One Reacher-v5 episode through a ``Recorder`` in a plain gymnasium loop; returns the env's own
    ``xpos``, ``xquat`` and fingertip position after every step."""
    env = gymnasium.make("Reacher-v5", max_episode_steps=steps)
    policy = byo_factories.reacher_policy()
    bins = ActionTokenizer(policy.vocab_size, action_dim=2, actions_per_chunk=1)
    data, fingertip = env.unwrapped.data, env.unwrapped.model.body("fingertip").id
    xpos, xquat, tip = [], [], []
    with capsviz.Recorder(env, policy, bins.decode, preset("caps_always", n_mcmc=3), out=out, task="Reacher-v5",
                          signals=signals) as rec:  # fmt: skip
        obs, info = env.reset(seed=3)
        rec.start_episode(seed=3, instruction="reach the target", obs=obs)
        done = terminated = False
        while not done:
            for action in rec.decide(torch.as_tensor(obs, dtype=torch.float32)[None]):
                obs, _, terminated, truncated, info = env.step(action)
                rec.step(action, obs=obs, info=info)
                xpos.append(data.xpos.copy()), xquat.append(data.xquat.copy()), tip.append(data.xpos[fingertip].copy())
                if done := terminated or truncated:
                    break
        rec.end_episode(terminated=terminated, info=info)
    env.close()
    return xpos, xquat, tip


def test_a_recorder_in_your_own_loop_records_the_bodies_where_the_env_had_them(tmp_path: Path) -> None:
    xpos, xquat, tip = run_reacher(tmp_path)
    trace = read_episode(tmp_path / "episode_0000.rrd")
    assert trace.n_steps == len(xpos) == 50 and trace.ended is not None
    np.testing.assert_allclose(np.stack([s.body_pos for s in trace.steps]), np.stack(xpos), atol=1e-6)
    np.testing.assert_allclose(np.stack([s.body_quat for s in trace.steps]), np.stack(xquat), atol=1e-6)
    np.testing.assert_allclose(np.stack([s.ee_pos for s in trace.steps]), np.stack(tip), atol=1e-6)  # the deepest body
    assert trace.started.body_names == ("world", "body0", "body1", "fingertip", "target")


def test_a_recorder_records_every_decision_with_its_proposals_and_true_ghost_paths(tmp_path: Path) -> None:
    _, _, tip = run_reacher(tmp_path)
    trace = read_episode(tmp_path / "episode_0000.rrd")
    assert len(trace.chunks) == 50 and all(c.gate_fired for c in trace.chunks)  # caps_always: System 2 on every chunk
    assert all(len(c.cut) == 3 and c.entropy.shape == (2,) and np.isfinite(c.gate_value) for c in trace.chunks)
    assert sum(int(c.accepted.sum()) for c in trace.chunks) > 0
    for c in trace.chunks:  # the executed chunk's roll-out in scratch data is where the env went
        assert c.ghost_paths is not None and c.ghost_paths.shape == (3, GHOST_HORIZON, 3)  # the chunk, then its action held
        np.testing.assert_allclose(c.executed_path[0], tip[c.step], atol=1e-5)


def test_the_recorded_scene_is_the_envs_own_compiled_model_with_every_visible_mesh(tmp_path: Path) -> None:
    import rerun.chunk as rc

    run_reacher(tmp_path, steps=5)
    env = gymnasium.make("Reacher-v5")
    model = env.unwrapped.model
    trace = read_episode(tmp_path / "episode_0000.rrd")
    scene = Path(trace.started.scene)
    assert scene.parent == tmp_path and model_hash(load_mjcf(scene)) == model_hash(model) == trace.started.model_hash
    store = rc.RrdReader(tmp_path / "episode_0000.rrd").store().stream().collect()
    table = store.reader(index=None, contents=["/world/bodies/**"]).to_arrow_table()
    meshes = {c: table.column(c)[0].as_py() for c in table.column_names if c.endswith(":Mesh3D:vertex_positions")}
    drawn = [g for g in visible_geoms(model) if geom_mesh(model, g) is not None]
    assert len(meshes) == len(drawn) > 0
    counts = sorted(len(v) for v in meshes.values())
    assert counts == sorted(len(geom_mesh(model, g).vertices) for g in drawn)


def test_without_task_signals_the_recording_leaves_them_out_and_inspect_says_so(tmp_path: Path) -> None:
    from capsviz.inspect.summary import format_report, summarize_run

    run_reacher(tmp_path, steps=5)
    trace = read_episode(tmp_path / "episode_0000.rrd")
    assert not trace.has_progress and all(s.progress is None and s.subgoal is None for s in trace.steps)
    assert trace.ended.success is None and trace.ended.reason.code.value == "timeout"
    report = format_report(summarize_run([trace]))
    assert "from an env that reports no success" in report and "no task progress signal recorded" in report


def test_task_signals_from_a_callback_are_recorded(tmp_path: Path) -> None:
    def signals(info: dict) -> dict:
        distance = float(-info.get("reward_dist", 0.0))
        return {"progress": max(0.0, 1.0 - distance / 0.4), "subgoal": "reach", "subgoal_index": 0,
                "subgoal_distance": distance, "success": distance < 0.01}  # fmt: skip

    run_reacher(tmp_path, signals=signals, steps=8)
    trace = read_episode(tmp_path / "episode_0000.rrd")
    assert trace.has_progress and trace.steps[3].subgoal == "reach"
    assert all(0.0 <= s.progress <= 1.0 for s in trace.steps)
    assert trace.ended.success is False


def test_a_recorder_refuses_an_out_directory_that_holds_recordings(tmp_path: Path) -> None:
    run_reacher(tmp_path, steps=2)
    before = (tmp_path / "episode_0000.rrd").read_bytes()
    with pytest.raises(FileExistsError, match="already holds recordings"):
        run_reacher(tmp_path, steps=2)
    assert (tmp_path / "episode_0000.rrd").read_bytes() == before


@pytest.mark.slow
def test_capsviz_record_runs_a_registered_gymnasium_env_then_inspect_and_the_viser_review_read_it(tmp_path: Path) -> None:
    from capsviz.apps.review import serve_traces

    out = tmp_path / "run"
    record = [sys.executable, "-m", "capsviz", "record", "--env", "Reacher-v5", "--policy", "byo_factories:reacher_policy",
              "--episodes", "2", "--gamma", "0.5", "--out", str(out), "--quiet"]  # fmt: skip
    proc = subprocess.run(record, env=ENV, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert "the env reports no success" in proc.stdout
    summary = subprocess.run([sys.executable, "-m", "capsviz", "inspect", str(out), "--summary"], env=ENV,
                             capture_output=True, text=True, timeout=300)  # fmt: skip
    assert summary.returncode == 0, summary.stderr
    assert "2 episode(s) of Reacher-v5" in summary.stdout and "timeout@49" in summary.stdout

    traces = read_run(out)
    env = gymnasium.make("Reacher-v5")  # replay the recorded actions in a fresh env: the poses are the env's own
    for trace in traces:
        env.reset(seed=trace.started.seed)
        for st in trace.steps:
            env.step(st.action)
            np.testing.assert_allclose(st.body_pos, env.unwrapped.data.xpos, atol=1e-5)
        assert all(c.executed_path is not None for c in trace.chunks)  # ghost paths, rolled out in the recording process
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    app = serve_traces(traces, port=port, block=False, print_fn=lambda _: None)
    try:
        view = app.views[0]
        assert view._scene is not None and view._scene.node_count > 0
        app.show(20)
        assert "step **21**" in view.status.content and "no progress or subgoal signal recorded" in view.status.content
        np.testing.assert_allclose(np.asarray(view._ee.position), traces[0].steps[20].ee_pos, atol=1e-6)
    finally:
        app.server.stop()


@pytest.mark.slow
def test_the_readme_example_of_your_own_loop_is_the_example_file_and_says_what_it_wrote(tmp_path: Path) -> None:
    readme = (REPO / "README.md").read_text()
    block = re.search(r"<!-- example: own-loop -->\s*```python\n(.*?)```", readme, re.S)
    assert block is not None, "README.md lost its own-loop example"
    assert block.group(1) in (REPO / "examples" / "own_loop.py").read_text(), "README's own-loop example is not examples/own_loop.py"
    proc = subprocess.run([sys.executable, "-m", "examples.own_loop"], cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    out = Path("runs") / "own-loop"
    traces = read_run(tmp_path / out)
    assert len(traces) == 2 and all(t.n_steps > 0 and t.chunks for t in traces)
    lines = proc.stdout.splitlines()
    assert lines[0].startswith(f"capsviz.Recorder wrote 2 episode(s) to {out}/: episode_0000.rrd, episode_0001.rrd (scene: ")
    assert f"rerun {out / 'episode_0000.rrd'}" in lines[1] and f"capsviz inspect {out} --summary" in lines[2]
    assert lines[3].endswith(f"capsviz inspect {out}")
    scene = lines[0].split("(scene: ")[1].rstrip(")")
    assert (tmp_path / out / scene).is_file() and all((tmp_path / out / f"episode_000{i}.rrd").is_file() for i in range(2))
    # the commands it prints work on what it wrote
    summary = subprocess.run([sys.executable, "-m", "capsviz", "inspect", str(out), "--summary"], cwd=tmp_path, env=ENV,
                             capture_output=True, text=True, timeout=600)  # fmt: skip
    assert summary.returncode == 0 and "2 episode(s) of InvertedPendulum-v5" in summary.stdout, summary.stderr


def test_the_recorders_report_without_files_says_so() -> None:
    env = gymnasium.make("InvertedPendulum-v5", max_episode_steps=2)
    policy = byo_factories.pendulum_policy()
    bins = ActionTokenizer(policy.vocab_size, action_dim=1, actions_per_chunk=policy.chunk_len)
    with capsviz.Recorder(env, policy, bins.decode, preset("greedy")) as rec:
        assert rec.report() == "capsviz.Recorder: 0 episode(s), nothing (no out, no connect)"
        assert rec.recordings == []
    env.close()


def textured_scene(root: Path) -> Path:
    """A user's MJCF with its own assets: an OBJ mesh with texture coordinates and a PNG texture, on a hinge
    driven by a motor."""
    import cv2

    (root / "assets").mkdir()
    image = np.zeros((16, 16, 3), np.uint8)
    image[:8, :, 2] = 255  # a red top half (BGR on disk) and a green bottom half
    image[8:, :, 1] = 255
    cv2.imwrite(str(root / "assets" / "paint.png"), image)
    (root / "assets" / "tile.obj").write_text(  # a square pyramid, its apex in the middle of the texture
        "v 0 0 0\nv 0.1 0 0\nv 0 0.1 0\nv 0.1 0.1 0\nv 0.05 0.05 0.05\nvt 0 0\nvt 1 0\nvt 0 1\nvt 1 1\nvt 0.5 0.5\n"
        "f 1/1 3/3 2/2\nf 2/2 3/3 4/4\nf 1/1 2/2 5/5\nf 2/2 4/4 5/5\nf 4/4 3/3 5/5\nf 3/3 1/1 5/5\n"
    )
    scene = root / "scene.xml"
    scene.write_text("""<mujoco><compiler assetdir="assets"/>
      <asset><texture name="paint" type="2d" file="paint.png"/><material name="paint" texture="paint"/>
             <mesh name="tile" file="tile.obj"/></asset>
      <worldbody><body name="arm"><joint name="hinge" type="hinge" axis="0 0 1"/>
        <geom type="mesh" mesh="tile" material="paint" mass="0.1"/>
        <body name="tip" pos="0.1 0 0"><geom type="sphere" size="0.01" mass="0.01"/></body></body></worldbody>
      <actuator><motor joint="hinge" gear="1"/></actuator></mujoco>""")
    return scene


def test_a_users_textured_mesh_asset_is_recorded_with_its_texture_from_a_bare_mjmodel(tmp_path: Path) -> None:
    import mujoco
    import rerun.chunk as rc

    from capsviz.sim.meshes import geom_texture

    model = mujoco.MjModel.from_xml_path(str(textured_scene(tmp_path)))
    data = mujoco.MjData(model)
    policy = byo_factories.LinearTokenPolicy(chunk_len=2)
    bins = ActionTokenizer(policy.vocab_size, action_dim=1, actions_per_chunk=2)
    out = tmp_path / "run"
    with capsviz.Recorder(model, policy, bins.decode, preset("greedy"), data=data, out=out, ee="tip") as rec:
        rec.start_episode(seed=0, obs=data.qpos)
        for _ in range(3):
            for action in rec.decide(torch.as_tensor(np.concatenate([data.qpos, data.qvel]), dtype=torch.float32)[None]):
                data.ctrl[:] = action
                mujoco.mj_step(model, data, nstep=5)
                rec.step(action, obs=data.qpos)
        rec.end_episode()
    trace = read_episode(out / "episode_0000.rrd")
    assert trace.n_steps == 6 and all(c.executed_path is None for c in trace.chunks)  # no known stepping: no ghosts
    np.testing.assert_allclose(trace.steps[-1].ee_pos, data.xpos[model.body("tip").id], atol=1e-6)
    store = rc.RrdReader(out / "episode_0000.rrd").store().stream().collect()
    table = store.reader(index=None, contents=["/world/bodies/**"]).to_arrow_table()
    textures = [c for c in table.column_names if c.endswith(":Mesh3D:albedo_texture_buffer")]
    uvs = [c for c in table.column_names if c.endswith(":Mesh3D:vertex_texcoords")]
    assert len(textures) == len(uvs) == 1
    _, uv, image = geom_texture(model, 0)
    assert np.asarray(table.column(textures[0])[0].as_py(), np.uint8).tobytes() == image.tobytes()
    np.testing.assert_allclose(np.asarray(table.column(uvs[0])[0].as_py()), uv)


def test_the_viser_scene_draws_a_textured_geom_with_its_texture(tmp_path: Path) -> None:
    import mujoco
    import viser

    from capsviz.viewer.scene import MjcfScene

    model = mujoco.MjModel.from_xml_path(str(textured_scene(tmp_path)))
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    server = viser.ViserServer(host="127.0.0.1", port=port, verbose=False)
    try:
        scene = MjcfScene(server, model)
        assert scene.node_count == 2  # the textured pyramid and the sphere
        with_image = [b for b in scene._batches if b"image/png" in b.handle.glb_data]  # the GLB embeds the texture
        assert len(with_image) == 1 and list(with_image[0].geoms) == [0]
    finally:
        server.stop()


def test_a_recorder_with_a_viser_port_shows_the_running_episode_as_it_steps() -> None:
    env = gymnasium.make("Reacher-v5", max_episode_steps=6)
    policy = byo_factories.reacher_policy()
    bins = ActionTokenizer(policy.vocab_size, action_dim=2, actions_per_chunk=1)
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    with capsviz.Recorder(env, policy, bins.decode, preset("caps_always", n_mcmc=2), viser_port=port) as rec:  # no files
        assert rec.out is None and rec.viser_url is not None
        obs, _ = env.reset(seed=0)
        rec.start_episode(seed=0, obs=obs)
        for _ in range(4):
            action = rec.decide(torch.as_tensor(obs, dtype=torch.float32)[None])[0]
            obs, *_ = env.step(action)
            rec.step(action, obs=obs)
            assert f"step **{rec._steps}** / {rec._steps} (running)" in rec._view.status.content
        np.testing.assert_allclose(np.asarray(rec._view._ee.position), env.unwrapped.data.xpos[3], atol=1e-6)
        rec.end_episode()
        assert "ended (no success signal)" in rec._view.status.content
    env.close()


@pytest.mark.browser
def test_the_viser_review_of_a_recording_of_your_own_loop_scrubs_in_a_real_browser(tmp_path: Path) -> None:
    from helpers import free_port
    from test_viewer import browser_page, wait_for

    from capsviz.apps.review import serve_traces

    _, _, tip = run_reacher(tmp_path, steps=8)
    app = serve_traces(read_run(tmp_path), port=free_port(), block=False, print_fn=lambda _: None)
    try:
        with browser_page(app.url, "Next step") as page:
            for step in (1, 2, 3):  # the page's own button, clicked in the browser
                page.get_by_role("button", name="Next step", exact=True).click(timeout=120_000)
                wait_for(lambda: app.step == step, timeout=120.0, what="the server to follow the button")
            np.testing.assert_allclose(np.asarray(app.views[0]._ee.position), tip[3], atol=1e-5)  # the env's own fingertip
            page.get_by_text("no progress or subgoal signal recorded", exact=False).first.wait_for(timeout=60_000)
    finally:
        app.server.stop()


def test_a_recorder_with_connect_streams_the_episode_to_a_running_rerun_viewer(tmp_path: Path) -> None:
    import signal

    from helpers import free_port, wait_for

    from capsviz.apps.rerun_web import listening

    port, saved = free_port(), tmp_path / "received.rrd"
    # A native Rerun "viewer" that listens for the SDK and writes what it receives to a file (no display needed).
    viewer = subprocess.Popen([str(Path(sys.executable).with_name("rerun")), "--save", str(saved), "--port", str(port)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)  # fmt: skip
    try:
        wait_for(lambda: listening("127.0.0.1", port), timeout=120.0, what="the Rerun viewer to listen")
        env = gymnasium.make("Reacher-v5", max_episode_steps=6)
        policy = byo_factories.reacher_policy()
        bins = ActionTokenizer(policy.vocab_size, action_dim=2, actions_per_chunk=1)
        with capsviz.Recorder(env, policy, bins.decode, preset("caps_always", n_mcmc=2), task="Reacher-v5",
                              connect=f"rerun+http://127.0.0.1:{port}/proxy") as rec:  # fmt: skip
            obs, _ = env.reset(seed=1)
            rec.start_episode(seed=1, obs=obs)
            done = False
            while not done:
                action = rec.decide(torch.as_tensor(obs, dtype=torch.float32)[None])[0]
                obs, _, terminated, truncated, info = env.step(action)
                rec.step(action, obs=obs, info=info)
                done = terminated or truncated
            rec.end_episode(info=info)

        def received() -> bool:
            try:
                trace = read_episode(saved)
            except Exception:  # noqa: BLE001 - not written (completely) yet
                return False
            return trace.n_steps == 6 and trace.ended is not None

        wait_for(received, timeout=120.0, what="the viewer to have the whole episode")
        assert len(read_episode(saved).chunks) == 6
    finally:
        os.killpg(viewer.pid, signal.SIGTERM)  # the wrapper and the viewer it started
        viewer.wait(timeout=60)


@pytest.mark.slow
def test_the_readme_command_finds_a_factory_in_the_current_directory_through_the_console_script(tmp_path: Path) -> None:
    """``capsviz record --env ... --policy examples.gym_token_policy:...`` from the repository root, as the README
    runs it: the console script (unlike ``python -m``) does not put the current directory on the path itself."""
    script = Path(sys.executable).parent / "capsviz"
    if not script.exists():
        pytest.skip("no capsviz console script beside this Python")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    done = subprocess.run([str(script), "record", "--env", "Reacher-v5", "--policy", "examples.gym_token_policy:make_reacher_policy",
                           "--episodes", "1", "--gamma", "0.5", "--out", str(tmp_path / "reacher"), "--quiet"],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=600)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert len(read_run(tmp_path / "reacher")) == 1


def test_the_recorders_event_arrays_are_those_of_the_detokenizer_called_on_every_chunk() -> None:
    """The Recorder decodes a bound ``ActionTokenizer.decode`` by table lookup and reuses the executed actions
    for a greedy chunk it kept; what its events hold is element for element the detokenizer's own output."""
    from capsviz.apps.instrument import _Detokenize
    from capsviz.caps import decode_chunk
    from capsviz.runtime.loop import BinTable, DecisionArrays

    policy = byo_factories.reacher_policy()
    bins = ActionTokenizer(policy.vocab_size, action_dim=2, actions_per_chunk=1)
    scaled = lambda tokens: 0.5 * bins.decode(tokens)  # noqa: E731 - a user's own detokenizer: no table
    assert BinTable(_Detokenize(bins.decode, policy)).values is not None and BinTable(_Detokenize(scaled, policy)).values is None
    contexts = torch.randn(32, 10, generator=torch.Generator().manual_seed(0))
    decision = decode_chunk(policy, contexts, preset("caps_always", n_mcmc=4), seeds=torch.arange(32))
    changed = decision.changed
    assert bool(changed.any()) and not bool(changed.all())  # both kinds of item in the batch
    for detokenize in (bins.decode, scaled):
        table = BinTable(_Detokenize(detokenize, policy))
        executed = np.asarray(detokenize(decision.tokens), np.float32)
        arrays = DecisionArrays.of(decision, table, executed)
        np.testing.assert_array_equal(arrays.greedy_actions, np.asarray(detokenize(decision.greedy_tokens), np.float32))
        np.testing.assert_array_equal(table(decision.tokens.numpy()), executed)
        assert arrays.system2 is not None
        np.testing.assert_array_equal(arrays.system2.proposal_actions[arrays.system2.ran],
                                      np.asarray(detokenize(decision.system2.proposal[torch.from_numpy(arrays.system2.ran)]), np.float32))  # fmt: skip
