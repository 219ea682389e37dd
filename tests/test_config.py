"""ControllerConfig: profiles, file loading, validation errors naming the field, the command."""

import numpy as np
import pytest

from cduuf_mav.commands import config as config_cmd
from cduuf_mav.config import ConfigError, ControllerConfig, default_config, literal_config, load_config


def test_literal_profile_is_the_paper():
    c = literal_config()
    assert (c.c_assign, c.l_slack, c.eps, c.kappa, c.delta_max, c.d_min_m) == (1e5, 1e-5, 0.5, 1e5, 1e4, 1.0)
    np.testing.assert_array_equal(c.p_matrix(), np.block([[0.5 * np.eye(3), np.eye(3)], [np.eye(3), 3 * np.eye(3)]]))
    assert c.w3_form == "linear" and c.w3_rate == 0.5
    assert c.matched_slack_cap == float("inf") and c.matched_slack_weight == 0.0
    assert not c.scale_17d and not c.cbf_rhs_clip and c.hysteresis_rel == 0.0


def test_default_profile():
    c = load_config()
    assert c == default_config() == ControllerConfig().validate()
    assert c.profile == "default" and c.matched_slack_weight == pytest.approx(10 * c.l_slack * c.kappa**2)
    assert c.backend == "auto" and c.cbf_enabled and c.dt_s == 0.02


def test_file_then_overrides(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('profile = "literal"\nkappa = 1e6\ndt_s = 0.05\n')
    c = load_config(f, overrides={"dt_s": 0.01, "cbf_enabled": False})
    assert c.profile == "literal" and c.w3_form == "linear"  # profile values under the file's keys
    assert c.kappa == 1e6 and c.dt_s == 0.01 and not c.cbf_enabled
    f.write_text("[controller]\nbackend = \"scip\"\n")
    assert load_config(f).backend == "scip"


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ("kappaa = 3.0", "kappaa"),
        ("p1 = [[1.0, 0.0], [0.0, 1.0]]", "p1"),
        ("delta_max = -1.0", "delta_max"),
        ("time_limit_s = -0.1", "time_limit_s"),
        ("p1 = [[-1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]", "p1"),
        ("p2 = [[3.0, 0, 0], [0, 3.0, 0], [0, 0, 3.0]]", "not positive definite"),
        ('backend = "mosek"', "backend"),
        ("threads = 0", "threads"),
        ("matched_slack_cap = -1.0", "matched_slack_cap"),
        ('profile = "fast"', "profile"),
        ("kappa = 0.5", "kappa"),
    ],
)
def test_bad_files_name_the_field(tmp_path, text, field):
    f = tmp_path / "bad.toml"
    f.write_text(text + "\n")
    with pytest.raises(ConfigError, match=field):
        load_config(f)
    assert config_cmd.main(["check", str(f)]) == 2


def test_defaults_command_round_trips(tmp_path, capsys):
    for profile in ("default", "literal"):
        out = tmp_path / f"{profile}.toml"
        assert config_cmd.main(["defaults", "--profile", profile, "--out", str(out)]) == 0
        assert "# C in (17a)" in out.read_text()
        assert load_config(out) == load_config(overrides={"profile": profile})
        assert config_cmd.main(["check", str(out)]) == 0
    assert config_cmd.main(["defaults"]) == 0
    assert "matched_slack_weight" in capsys.readouterr().out


def test_scenario_controller_tables_are_valid():
    """Every packaged scenario's [controller] table loads into its profile with exactly its keys
    changed, to its values (paper-sinusoid-nocbf: the CBF rows off, nothing else)."""
    import json

    import msgspec

    from cduuf_mav.scenario import load_scenario, packaged_scenarios

    def plain(cfg: ControllerConfig) -> dict:
        return json.loads(json.dumps(msgspec.to_builtins(cfg)))

    names = packaged_scenarios()
    assert {"paper-circles", "paper-sinusoid", "paper-sinusoid-nocbf"} <= set(names)
    for name in names:
        table = load_scenario(name).controller
        base = plain(load_config(overrides={"profile": table.get("profile", "default")}))
        got = plain(load_config(overrides=table))
        changed = {k: v for k, v in got.items() if v != base[k]}
        assert changed == json.loads(json.dumps({k: v for k, v in table.items() if k != "profile" and v != base[k]})), name
        assert set(table) <= set(got), name  # no unknown key slipped through
    nocbf = load_config(overrides=load_scenario("paper-sinusoid-nocbf").controller)
    assert nocbf.cbf_enabled is False and nocbf == default_config(cbf_enabled=False)
