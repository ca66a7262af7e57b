import pytest

from dronehold import config
from dronehold.errors import ConfigError


def test_shipped_file_equals_defaults():
    # etc/dronehold.toml documents every key with its default; drift is a bug
    shipped = config.load(config.DEFAULT_CONFIG)
    assert shipped.to_dict() == config.Settings().to_dict()


def _write(tmp_path, text):
    p = tmp_path / "c.toml"
    p.write_text(text)
    return p


def test_seed_keys_load(tmp_path):
    p = _write(tmp_path, '[control]\npid = [0.5, 0, 0.5]\nprint_control = true\n'
                         '[application]\nreplay_file = "replay123"\nprint_navdata = false\nslowdown_times = 2\nno_interactive = true\n')
    s = config.load(p)
    assert s.control.pid == (0.5, 0.0, 0.5)
    assert s.control.print_control is True
    assert s.application.slowdown_times == 2.0 and s.application.no_interactive


@pytest.mark.parametrize("text, words", [
    ("[drone]\nhots = '1.2.3.4'\n", ["c.toml", "drone.hots", "known keys"]),
    ("[dron]\n", ["unknown section", "dron"]),
    ("[drone]\nat_port = 'x'\n", ["drone.at_port", "integer"]),
    ("[drone]\nat_port = 70000\n", ["drone.at_port", "maximum"]),
    ("[control]\npid = [1, 2]\n", ["control.pid", "3 items"]),
    ("[control]\nprint_control = 1\n", ["control.print_control", "true or false"]),
    ("[drone]\nvideo_fps = 20\n", ["drone.video_fps", "not one of"]),
    ("not toml [", ["not valid TOML"]),
])
def test_bad_files_name_key_and_expectation(tmp_path, text, words):
    p = _write(tmp_path, text)
    with pytest.raises(ConfigError) as exc:
        config.load(p)
    for w in words:
        assert w in str(exc.value)


def test_missing_named_file_is_an_error(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        config.load(tmp_path / "nope.toml")


def test_config_check_command(capsys, tmp_path):
    from dronehold.cli import main
    assert main(["config", "check", str(config.DEFAULT_CONFIG)]) == 0
    assert "[control]" in capsys.readouterr().out
    bad = _write(tmp_path, "[link]\nsend_period_s = 1.0\n")
    assert main(["config", "check", str(bad)]) == 1
    assert "link.send_period_s" in capsys.readouterr().err


def test_settings_are_frozen():
    s = config.Settings()
    with pytest.raises(Exception):
        s.drone.host = "x"  # type: ignore[misc]
