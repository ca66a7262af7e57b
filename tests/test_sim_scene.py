"""Scene files: the shipped scenes load, errors name the file and the key, floor below."""

from pathlib import Path

import numpy as np
import pytest

from dronehold.config import SCENES_DIR
from dronehold.errors import ConfigError
from dronehold.sim.scene import Scene


@pytest.mark.parametrize("name", ["room", "facade", "corridor", "office"])
def test_shipped_scenes_load(name):
    scene = Scene.load(SCENES_DIR / f"{name}.toml")
    assert scene.name == name
    assert len(scene.surfaces) >= 6
    for s in scene.surfaces:
        assert s.texture.dtype == np.uint8 and s.texture.ndim == 2
        assert len(s.pyramid) >= 2


def test_same_seed_same_textures():
    a = Scene.load(SCENES_DIR / "room.toml")
    b = Scene.load(SCENES_DIR / "room.toml")
    assert all(np.array_equal(x.texture, y.texture) for x, y in zip(a.surfaces, b.surfaces))


def test_table_is_a_floor_step_with_texture():
    scene = Scene.load(SCENES_DIR / "room.toml")
    z_table, q_table = scene.floor_below(0.4, 1.6)
    z_floor, q_floor = scene.floor_below(-1.0, 0.0)
    assert z_table == pytest.approx(0.72)
    assert z_floor == 0.0
    assert q_floor > 0.12 and q_table > 0.0


def test_corridor_floor_is_poor_for_optical_flow():
    room = Scene.load(SCENES_DIR / "room.toml").floor_below(0, 0)[1]
    corridor = Scene.load(SCENES_DIR / "corridor.toml").floor_below(0, 0)[1]
    assert corridor < 0.12 < room


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "bad.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("text, key", [
    ("[scene]\nlight = 'dark'\n", "scene.light"),
    ("[scene]\nlihgt = 0.3\n", "scene.lihgt"),
    ("[room]\nsize_m = [1, 2]\n", "room.size_m"),
    ("[[box]]\ncentre_m = [0, 0]\nsize_m = [1, 1, -1]\n", "size_m"),
    ("[[plane]]\norigin_m = [0,0,0]\nu_m = [1,0,0]\nv_m = [0,0,-1]\ntexture = { type = 'marble' }\n", "marble"),
    ("[[plane]]\norigin_m = [0,0,0]\nu_m = [1,0,0]\nv_m = [0,0,-1]\ntexture = { type = 'image', file = 'nope.png' }\n", "nope.png"),
    ("[[disturbance]]\ntype = 'push'\nt_s = 1\ndistance = 0.2\n", "disturbance[0].distance"),
    ("[[disturbance]]\ntype = 'occlusion'\nt_s = 3\nuntil_s = 2\n", "disturbance[0].until_s"),
    ("[[disturbance]]\ntype = 'earthquake'\n", "disturbance[0].type"),
    ("[wind]\nmean_m_s = 3\n", "wind.mean_m_s"),
    ("not toml = = =\n", "not valid TOML"),
])
def test_errors_name_file_and_key(tmp_path, text, key):
    p = _write(tmp_path, text)
    with pytest.raises(ConfigError) as e:
        Scene.load(p)
    assert str(p) in str(e.value) and key in str(e.value)


def test_missing_file_is_a_clear_error(tmp_path):
    with pytest.raises(ConfigError, match="scene file not found"):
        Scene.load(tmp_path / "absent.toml")


def test_image_texture_relative_to_scene_file(tmp_path):
    import cv2
    img = (np.indices((40, 60)).sum(axis=0) % 2 * 200).astype(np.uint8)
    (tmp_path / "tex").mkdir()
    cv2.imwrite(str(tmp_path / "tex" / "a.png"), img)
    p = _write(tmp_path, "[[plane]]\norigin_m = [0,2,2]\nu_m = [1,0,0]\nv_m = [0,0,-1]\n"
                         "texture = { type = 'image', file = 'tex/a.png' }\n")
    scene = Scene.load(p)
    assert scene.surfaces[0].texture.std() > 10


def test_disturbances_sorted_by_time():
    raw = {"disturbance": [{"type": "video_dropout", "t_s": 5.0, "until_s": 6.0},
                           {"type": "push", "t_s": 2.0, "distance_m": 0.2, "direction_deg": 90}]}
    scene = Scene.from_dict(raw)
    assert [d.kind for d in scene.disturbances] == ["push", "video_dropout"]


def test_chessboard_scene_entry(tmp_path):
    p = _write(tmp_path, "[scene]\nlight = 1.0\n[[chessboard]]\ncols = 7\nrows = 5\nsquare_m = 0.04\n"
                         "centre_m = [0.2, 1.5, 1.0]\nyaw_deg = 15\n")
    scene = Scene.load(p)
    (board,) = scene.chessboards
    assert board.pattern_size == (6, 4)
    corners = board.corners_world()
    assert corners.mean(axis=0) == pytest.approx([0.2, 1.5, 1.0], abs=1e-9)
    # the printed side faces a viewer looking along heading 15 deg: board z = that direction
    z = board.T_world_from_board[:3, 2]
    assert z == pytest.approx([np.sin(np.radians(15)), np.cos(np.radians(15)), 0.0], abs=1e-9)
    # rows run down, and neighbouring corners are one square apart
    assert np.linalg.norm(corners[1] - corners[0]) == pytest.approx(0.04)
    assert corners[6][2] < corners[0][2]
