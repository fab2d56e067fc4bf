"""Profiles: the shipped ones validate; bad ones give exit 2 and `FILE: dotted.path: reason`."""

from __future__ import annotations

import subprocess
import sys

import pytest

from companion.cli import main
from companion.config import ControllerConfig, ProfileError, load_profile, profile_to_toml
from px4mock import REPO


def test_shipped_profiles_validate_and_hold_the_papers_values(capsys):
    assert main(["profile", "validate", "indoor", "outdoor"]) == 0
    ind, out = load_profile("indoor"), load_profile("outdoor")
    t = ind.tracker
    assert (t.lambda_iou, t.lambda_ekf, t.lambda_map, t.memory_alpha) == (3.0, 3.0, 4.0, 0.9)
    assert t.ekf.q_diag == [0.01, 0.01, 0.01, 0.01, 0.1, 0.1] and t.ekf.r_diag == [0.5] * 4
    c = ind.controller
    assert (c.beta, c.mass_kg, c.pitch_accel_mps2, out.controller.pitch_accel_mps2) == (0.15, 1.3, 0.5, 5.0)
    paper = ControllerConfig()  # the schema's defaults are the paper's gains; the profiles fly stand-off's
    assert (paper.kp_phi, paper.kd_phi, paper.kp_tau, paper.kd_tau, paper.kp_psi, paper.kd_psi) == (
        0.05, 0.001, 0.08, 0.00025, 0.095, 0.0004)
    assert c.mode == out.controller.mode == "standoff"
    assert (c.kp_phi, c.kd_phi, c.kp_tau, c.kd_tau, c.kp_psi, c.kd_psi) == (0.006, 0.006, 0.006, 0.006, 0.05, 0.0004)
    assert (ind.camera.width_px, ind.camera.height_px, ind.camera.rate_hz, c.rate_hz) == (960, 544, 60.0, 100.0)
    assert out.tracker == ind.tracker  # outdoor extends indoor
    assert out.name == "outdoor" and out.controller.tilt_max_deg > c.tilt_max_deg


def test_show_round_trips(tmp_path, capsys):
    assert main(["profile", "show", "outdoor"]) == 0
    text = capsys.readouterr().out
    f = tmp_path / "resolved.toml"
    f.write_text("\n".join(line for line in text.splitlines() if not line.startswith("#")))
    assert load_profile(f).model_dump() == load_profile("outdoor").model_dump()
    assert profile_to_toml(load_profile(f)) == profile_to_toml(load_profile("outdoor"))


BAD = {
    "wrong_type": ('[controller]\nmass_kg = "heavy"\n', "controller.mass_kg"),
    "out_of_range_gain": ("[controller]\nkp_phi = -0.1\n", "controller.kp_phi"),
    "alpha_above_one": ("[tracker]\nmemory_alpha = 1.5\n", "tracker.memory_alpha"),
    "beta_below_zero": ("[controller]\nbeta = -0.2\n", "controller.beta"),
    "hover_thrust_one": ("[controller]\nhover_thrust_01 = 1.0\n", "controller.hover_thrust_01"),
    "thrust_order": ("[controller]\nthrust_min_01 = 0.6\nhover_thrust_01 = 0.5\n", "controller"),
    "unknown_key": ("[controller]\nkp_phii = 0.05\n", "controller.kp_phii: unknown key"),
    "unknown_section": ("[controler]\nmass_kg = 1.0\n", "controler: unknown key"),
    "nested_unknown": ("[tracker.ekf]\nq_diagonal = [1, 2]\n", "tracker.ekf.q_diagonal: unknown key"),
    "list_length": ("[tracker.ekf]\nr_diag = [0.5, 0.5]\n", "tracker.ekf.r_diag"),
    "bad_url": ('[link]\nconnect_url = "http://px4"\n', "link"),
    "bad_enum": ('[perception]\nbackend = "yolo"\n', "perception.backend"),
    "bad_toml": ("[controller\nmass_kg = 1\n", "<toml>: TOML syntax error"),
    "extends_missing": ('extends = "nope_not_here"\n', "extends: profile file not found"),
    "extends_not_string": ("extends = 3\n", "extends: must be a profile name"),
    "negative_rate": ("[camera]\nrate_hz = 0\n", "camera.rate_hz"),
    "principal_point": ("[camera]\ncx_px = 5000\n", "camera"),
    "token_off_loopback": ('[prompt]\nhost = "0.0.0.0"\n', "prompt"),
    # one forward push: the stand-off bound is controller.pitch_accel_mps2, no second field
    "standoff_accel_field_gone": ("[controller.standoff]\naccel_max_mps2 = 2.0\n",
                                  "controller.standoff.accel_max_mps2: unknown key"),
    "standoff_gains_gone": ("[controller.standoff]\nkp_phi = 0.01\n", "controller.standoff.kp_phi: unknown key"),
    "lost_sequence_empty": ("[safety]\ntarget_lost_sequence = []\n", "safety: Value error, target_lost_sequence"),
    "lost_sequence_hover_forever": ('[safety]\ntarget_lost_sequence = ["hold"]\n', "never an endless hover"),
    "lost_sequence_two_exits": ('[safety]\ntarget_lost_sequence = ["land", "rtl"]\n', "exactly one of"),
    "lost_sequence_unknown": ('[safety]\ntarget_lost_sequence = ["hover"]\n', "safety.target_lost_sequence.0"),
    # every field of the selected mode acts: the paper mode would ignore indoor's stand-off tuning
    "paper_mode_ignores_standoff": ('[controller]\nmode = "paper"\n',
                                    'controller: Value error, controller.mode = "paper" ignores controller.standoff.'),
}


@pytest.mark.parametrize("name", sorted(BAD))
def test_bad_profile_exit_2_names_the_field(tmp_path, capsys, name):
    body, expect = BAD[name]
    f = tmp_path / f"{name}.toml"
    f.write_text('extends = "indoor"\n' + body if not body.startswith(("extends", "[controller\n")) else body)
    assert main(["profile", "validate", str(f)]) == 2
    err = capsys.readouterr().err
    assert f"{f}: " in err and expect in err, err


def test_missing_file_and_cycle(tmp_path, capsys):
    missing = tmp_path / "absent.toml"
    assert main(["profile", "validate", str(missing)]) == 2
    assert f"{missing}: <file>: profile file not found" in capsys.readouterr().err
    a, b = tmp_path / "a.toml", tmp_path / "b.toml"
    a.write_text('extends = "b.toml"\n')
    b.write_text('extends = "a.toml"\n')
    assert main(["profile", "validate", str(a)]) == 2
    err = capsys.readouterr().err
    assert "extends: extends cycle" in err and str(a) in err
    c = tmp_path / "self.toml"
    c.write_text('extends = "self.toml"\n')
    with pytest.raises(ProfileError) as e:
        load_profile(c)
    assert e.value.errors[0][0] == "extends"


def test_one_bad_among_good_and_every_error_listed(tmp_path, capsys):
    f = tmp_path / "two.toml"
    f.write_text('extends = "indoor"\n[controller]\nkp_phi = -1\nbeta = 2\n')
    assert main(["profile", "validate", "indoor", str(f), "outdoor"]) == 2
    cap = capsys.readouterr()
    assert "indoor: ok" in cap.out and "outdoor: ok" in cap.out
    assert "controller.kp_phi" in cap.err and "controller.beta" in cap.err


def test_overrides_validate():
    p = load_profile("indoor")
    assert p.with_overrides({"link.connect_url": "udpin://127.0.0.1:1"}).link.connect_url == "udpin://127.0.0.1:1"
    with pytest.raises(ProfileError) as e:
        p.with_overrides({"safety.command_max_age_s": -1})
    assert e.value.errors[0][0] == "safety.command_max_age_s"


def test_cli_subprocess_exit_codes(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text('extends = "indoor"\n[safety]\ncommand_max_age_s = "soon"\n')
    r = subprocess.run([sys.executable, "-m", "companion", "profile", "validate", str(f)], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and f"{f}: safety.command_max_age_s:" in r.stderr and "Traceback" not in r.stderr
    r = subprocess.run([sys.executable, "-m", "companion", "profile", "validate", "indoor", "outdoor"], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr


SAYS_NOTHING = {
    "empty": ("", "empty profile"),
    "blank_lines": ("\n\n   \n", "empty profile"),
    "comments_only": ("# a profile\n# nothing else\n", "empty profile"),
    "tables_without_name": ("[controller]\nkp_phi = 0.05\n", "neither name nor extends"),
    "description_only": ('description = "x"\n', "neither name nor extends"),
}


@pytest.mark.parametrize("case", sorted(SAYS_NOTHING))
def test_a_profile_that_says_nothing_is_refused(tmp_path, capsys, case):
    body, reason = SAYS_NOTHING[case]
    f = tmp_path / f"{case}.toml"
    f.write_text(body)
    assert main(["profile", "validate", str(f)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"{f}: {reason}"), err  # FILE: reason, no field path
    assert main(["profile", "show", str(f)]) == 2
    assert capsys.readouterr().err.startswith(f"{f}: {reason}")
    with pytest.raises(ProfileError):
        load_profile(f)


def test_an_empty_parent_is_refused_through_extends(tmp_path, capsys):
    (tmp_path / "base.toml").write_bytes(b"")
    child = tmp_path / "child.toml"
    child.write_text('extends = "base.toml"\nname = "child"\n')
    assert main(["profile", "validate", str(child)]) == 2
    assert f"{tmp_path / 'base.toml'}: empty profile" in capsys.readouterr().err


def test_a_blank_name_is_refused_and_name_or_extends_alone_is_enough(tmp_path, capsys):
    f = tmp_path / "blank.toml"
    f.write_text('name = "  "\n')
    assert main(["profile", "validate", str(f)]) == 2
    assert f"{f}: name: must be a non-empty string" in capsys.readouterr().err
    only_name, only_extends = tmp_path / "n.toml", tmp_path / "e.toml"
    only_name.write_text('name = "mine"\n')
    only_extends.write_text('extends = "indoor"\n')
    assert main(["profile", "validate", str(only_name), str(only_extends)]) == 0


def test_run_refuses_an_empty_profile_at_start_up(tmp_path):
    f = tmp_path / "empty.toml"
    f.write_bytes(b"")
    r = subprocess.run([sys.executable, "-m", "companion", "run", "--profile", str(f), "--camera", "none"], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.strip().splitlines()[-1] == \
        f"{f}: empty profile: it must set name or extends (a failed write leaves such a file)", r.stderr
    assert "Traceback" not in r.stderr


def test_paper_mode_profile_without_standoff_fields_validates_and_round_trips(tmp_path, capsys):
    f = tmp_path / "paper.toml"
    f.write_text('name = "paper"\n[controller]\nmode = "paper"\npitch_accel_mps2 = 0.5\n'
                 '[controller.standoff]\ntarget_height_frac = 0.3\n')  # the flying-height setpoint reads it
    assert main(["profile", "validate", str(f)]) == 0
    p = load_profile(f)
    g = tmp_path / "resolved.toml"
    g.write_text(profile_to_toml(p))
    assert load_profile(g).model_dump() == p.model_dump()
    with pytest.raises(ProfileError, match="ignores controller.standoff.gain_size_mps2"):
        p.with_overrides({"controller.standoff.gain_size_mps2": 3.0})


def test_a_template_field_only_another_backend_reads_is_refused():
    import pytest
    from pydantic import ValidationError

    from companion.config import TrackerConfig

    with pytest.raises(ValidationError, match="template_search_factor"):
        TrackerConfig(template_backend="csrt", template_search_factor=4.0)
    with pytest.raises(ValidationError, match="template_min_conf"):
        TrackerConfig(template_backend="csrt", template_min_conf=0.3)  # csrt reports no confidence
    TrackerConfig(template_backend="off", template_min_conf=0.3)  # switched off: not an error
    TrackerConfig(template_backend="ncc", template_min_conf=0.3)
    with pytest.raises(ValidationError, match="csrt_admm_iterations"):
        TrackerConfig(template_backend="ncc", csrt_admm_iterations=3)  # a CSRT parameter, no CSRT
    TrackerConfig(template_backend="off", csrt_admm_iterations=3)
    with pytest.raises(ValidationError, match="csrt_use_segmentation"):
        TrackerConfig(template_backend="nanotrack", template_weights_dir="w", csrt_use_segmentation=False)
    TrackerConfig(template_backend="ncc", template_search_factor=4.0)
