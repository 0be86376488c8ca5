"""Scenario and scene files: every shipped file is valid and sensible; bad files give clear errors."""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from servocell.sim.scenario import SCENARIOS_DIR, ScenarioError, build_world, list_scenarios, load_scenario, scenario_from_dict
from servocell.sim.scene import SceneError, list_scenes, load_scene, scene_from_dict

PAPER_POINTS = ["pure_rotation", "pure_translation", "generic_displacement", "large_displacement", "planar"]
PAPER_LINES = ["lines_pure_translation", "lines_pure_rotation", "lines_complex_motion", "lines_laser_generic"]

GOOD = textwrap.dedent("""
    name = "x"
    scene = "board12"
    seed = 1
    [camera]
    fx = 800.0
    fy = 800.0
    cx = 320.0
    cy = 240.0
    width = 640
    height = 480
    [start]
    translation = [0.0, 0.0, 0.0]
    rotation_deg = [0.0, 0.0, -30.0]
""")


def write(tmp_path: Path, text: str, name: str = "bad.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_all_shipped_files_are_listed_and_valid():
    names = list_scenarios()
    for n in PAPER_POINTS + PAPER_LINES:
        assert n in names
    for n in names:
        sc = load_scenario(n)
        assert sc.name == n, f"{n}.toml: name must equal the file name"
        assert sc.description
    assert {"board12", "points", "planar", "trihedron"} <= set(list_scenes())
    b = load_scene("board12")
    assert len(b.marks) == 12 and sorted({m.centre[2] for m in b.marks}) == [0.0, 0.03, 0.06]
    assert np.allclose(b.T_object_goal[:3, 3], [0, 0, 0.6])


@pytest.mark.parametrize("name", PAPER_POINTS)
def test_points_experiments_keep_every_mark_in_view(name):
    w = build_world(name)
    for T in (w.T_base_camera, w.T_base_goal):  # start and desired images
        w.set_camera_pose(T)
        m = w.truth().marks
        assert m.visible.all() and m.in_image.all(), name


@pytest.mark.parametrize("name", PAPER_LINES)
def test_lines_experiments_see_the_trihedron(name):
    w = build_world(name)
    g = w.truth()
    W, H = 640, 480
    assert 0 <= g.junction_px[0] < W and 0 <= g.junction_px[1] < H
    ends = w.camera.project(g.lines.points_cam + 0.1 * g.lines.directions_cam)
    assert np.all((ends >= 0) & (ends < [W, H]))  # most of every edge in the image
    assert w.laser is not None and g.laser.hit_cam is not None
    assert w.laser.is_on == (name == "lines_laser_generic")


def test_bare_name_and_path_and_overrides(tmp_path):
    a = load_scenario("pure_rotation")
    b = load_scenario(SCENARIOS_DIR / "pure_rotation.toml")
    c = load_scenario("pure_rotation.toml")
    assert a.start == b.start == c.start
    d = load_scenario("pure_rotation", overrides={"effects": {"noise_sigma": 2.5}})
    assert d.effects.noise_sigma == 2.5 and d.effects.gain == 1.0
    p = write(tmp_path, GOOD, "mine.toml")
    assert load_scenario(p).scene == "board12"


def _err(tmp_path, text) -> str:
    with pytest.raises(ScenarioError) as ei:
        load_scenario(write(tmp_path, text))
    return str(ei.value)


def test_clear_errors_for_bad_scenarios(tmp_path):
    assert _err(tmp_path, GOOD.replace("rotation_deg = [0.0, 0.0, -30.0]", "rotation_deg = [0.0, -30.0]")) == \
        "scenario bad.toml: start.rotation_deg must be 3 numbers, got 2"
    assert "scenario bad.toml: start is required but missing" in _err(
        tmp_path, GOOD.split("[start]")[0])
    assert "scenario bad.toml: camera.fxx is not a known key" in _err(tmp_path, GOOD.replace("fx = 800.0", "fxx = 800.0"))
    assert "scenario bad.toml: camera.fx is required but missing" in _err(tmp_path, GOOD.replace("fx = 800.0", ""))
    assert "camera.fy" in _err(tmp_path, GOOD.replace("fy = 800.0", "fy = -1.0"))
    e = _err(tmp_path, GOOD + "\n[effects]\nnoise_sigma = -2\n")
    assert "effects.noise_sigma" in e and "greater than or equal to 0" in e
    e = _err(tmp_path, GOOD.replace('scene = "board12"', 'scene = "nosuch"'))
    assert "scene 'nosuch' not found" in e and "board12" in e
    e = _err(tmp_path, GOOD + '\n[laser]\norigin = [0.0, 0.0, 0.0]\ndirection = [0.0, 0.0, 0.0]\n')
    assert "laser.direction must be a non-zero vector" in e
    e = _err(tmp_path, GOOD.replace("translation = [0.0, 0.0, 0.0]", 'translation = ["a", 0.0, 0.0]'))
    assert "start.translation must be 3 finite numbers" in e
    e = _err(tmp_path, GOOD.replace("width = 640", "width = 640\ndistortion = [0.1, 0.0]"))
    assert "camera.distortion must be 4, 5 or 8 numbers" in e
    assert "not valid TOML" in _err(tmp_path, GOOD + "\n[start\n")
    with pytest.raises(ScenarioError, match="scenario 'nope' not found"):
        load_scenario("nope")


BOARD = textwrap.dedent("""
    name = "s"
    [goal]
    position = [0.0, 0.0, 0.6]
    look_at = [0.0, 0.0, 0.0]
    up = [0.0, 1.0, 0.0]
    [[face]]
    name = "board"
    vertices = [[-0.1, -0.1, 0.0], [0.1, -0.1, 0.0], [0.1, 0.1, 0.0], [-0.1, 0.1, 0.0]]
    grey = 25
    [[mark]]
    centre = [0.0, 0.0, 0.0]
    radius = 0.007
    face = "board"
""")


def _scene_err(text: str) -> str:
    import tomllib
    with pytest.raises(SceneError) as ei:
        scene_from_dict(tomllib.loads(text), "s.toml")
    return str(ei.value)


def test_clear_errors_for_bad_scenes():
    import tomllib
    assert len(scene_from_dict(tomllib.loads(BOARD), "s.toml").marks) == 1
    assert "s.toml: mark[0].face 'tabel' names no face (known: ['board'])" in _scene_err(
        BOARD.replace('face = "board"', 'face = "tabel"'))
    assert "s.toml: mark.0.radius" in _scene_err(BOARD.replace("radius = 0.007", "radius = -1"))
    assert "s.toml: goal must give exactly one of look_at or rotation_deg" in _scene_err(
        BOARD.replace("up = [0.0, 1.0, 0.0]", "up = [0.0, 1.0, 0.0]\nrotation_deg = [0.0, 0.0, 0.0]"))
    assert "not coplanar" in _scene_err(BOARD.replace("[-0.1, 0.1, 0.0]]", "[-0.1, 0.1, 0.05]]"))
    assert "s.toml: face board: polygon is not convex" in _scene_err(
        BOARD.replace("[0.1, 0.1, 0.0], [-0.1, 0.1, 0.0]]", "[0.0, -0.05, 0.0], [-0.1, 0.1, 0.0]]"))
    assert "s.toml: goal is required but missing" in _scene_err(BOARD.replace("[goal]", "[goal_pose]"))
    e = _scene_err(BOARD + "\n[[box]]\nname = 'b'\nmin = [0.0, 0.0, 0.0]\nmax = [0.1, -0.1, 0.1]\ngrey = 10\n")
    assert "box.0" in e and "must be < max" in e


@settings(max_examples=40, deadline=None)
@given(key=st.sampled_from(["start.translation", "start.rotation_deg", "goal.position", "laser.origin"]),
       n=st.integers(0, 6).filter(lambda k: k != 3))
def test_any_wrong_vector_length_is_reported_with_its_key(key, n):
    import tomllib
    data = tomllib.loads(GOOD)
    data["laser"] = {"origin": [0.0, 0.0, 0.0], "direction": [0.0, 0.0, 1.0]}
    data["goal"] = {"position": [0.0, 0.0, 0.6], "look_at": [0.0, 0.0, 0.0], "up": [0.0, 1.0, 0.0]}
    sec, k = key.split(".")
    data[sec][k] = [0.1] * n
    with pytest.raises(ScenarioError) as ei:
        scenario_from_dict(data, "h.toml")
    assert f"scenario h.toml: {key} must be 3 numbers, got {n}" in str(ei.value)


def test_goal_override_and_scene_path_relative_to_the_scenario(tmp_path):
    from servocell.sim.scene import SCENES_DIR
    (tmp_path / "my_board.toml").write_text((SCENES_DIR / "planar.toml").read_text().replace(
        'name = "planar"', 'name = "my_board"'))
    p = write(tmp_path, GOOD.replace('scene = "board12"', 'scene = "my_board.toml"') + textwrap.dedent("""
        [goal]
        position = [0.0, 0.0, 0.8]
        look_at = [0.0, 0.0, 0.0]
        up = [0.0, 1.0, 0.0]
    """), "mine.toml")
    w = build_world(load_scenario(p))
    assert w.scene.name == "my_board" and len(w.scene.marks) == 12
    T_obj_goal = np.linalg.inv(w.T_base_object) @ w.T_base_goal
    assert np.allclose(T_obj_goal[:3, 3], [0, 0, 0.8])
    w.set_camera_pose(w.T_base_goal)
    assert np.allclose(w.mark_depths(), 0.8)
