"""The ``servocell`` command line as a whole: the table of commands, the shared arguments, logging."""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import pkgutil
import subprocess
import sys
from importlib.metadata import version
from pathlib import Path

import pytest

import servocell.cell.cli as cli
from servocell.cell.cli import COMMANDS, build_parser, glue_negative_values, main
from servocell.cell.cli.args import load_cell_config, output_file, vector
from servocell.cell.config import shipped_configs

pytestmark = pytest.mark.timeout(120)

CONSOLE_SCRIPT = Path(sys.executable).parent / "servocell"


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:  # argparse has no public walk over its actions
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _command_paths(parser: argparse.ArgumentParser, path=()):
    """Every command and sub-command: (["sim", "points"], its parser), ..."""
    for name, child in _subparsers(parser).items():
        yield [*path, name], child
        yield from _command_paths(child, (*path, name))


def _options(parser: argparse.ArgumentParser) -> list[str]:
    return [s for a in parser._actions for s in a.option_strings if s.startswith("--")]


def _no_node_cell(tmp_path: Path) -> Path:
    """A cell whose only device is a laser on a serial port that does not exist: doctor fails fast."""
    p = tmp_path / "cell.toml"
    p.write_text(f'[cell]\nname = "bench"\n[laser]\nport = "{tmp_path / "no_such_tty"}"\n')
    return p


# --- version, help, the table of commands ------------------------------------------------------


def test_version_is_the_installed_one(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"servocell {version('servocell')}"


def test_top_level_help_lists_every_command_with_its_line_of_the_table(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps the lines
    for c in COMMANDS:
        assert f"{c.name} {' '.join(c.help.split())}" in text
    positions = [text.index(f" {c.name} {c.help.split()[0]}") for c in COMMANDS]
    assert positions == sorted(positions)  # in the table's order


@pytest.mark.parametrize("path", [p for p, _ in _command_paths(build_parser())], ids=" ".join)
def test_every_command_help_exits_0_and_names_its_options(path, capsys):
    parser = dict((tuple(p), q) for p, q in _command_paths(build_parser()))[tuple(path)]
    with pytest.raises(SystemExit) as exc:
        main([*path, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: servocell {' '.join(path)}")
    for option in _options(parser):
        assert option in out, f"servocell {' '.join(path)} --help does not name {option}"


def test_the_table_lists_exactly_the_command_modules_that_exist():
    in_cli = {f"servocell.cell.cli.{m.name}" for m in pkgutil.iter_modules(cli.__path__)}
    with_register = {m for m in in_cli if hasattr(importlib.import_module(m), "register")}
    modules = {c.module for c in COMMANDS}
    # every command module of cli/ is in the table, and the table names no module outside cli/
    assert with_register == modules
    for m in modules:
        assert callable(importlib.import_module(m).register), m
    assert len({c.name for c in COMMANDS}) == len(COMMANDS)
    assert set(_subparsers(build_parser())) == {c.name for c in COMMANDS}


def test_a_module_cannot_add_a_command_the_table_does_not_give_it():
    sub = argparse.ArgumentParser().add_subparsers()
    with pytest.raises(RuntimeError, match="'laser'"):
        cli._ModuleSubparsers(sub, "servocell.cell.cli.arm").add_parser("laser")
    with pytest.raises(RuntimeError, match="'jump'"):
        cli._ModuleSubparsers(sub, "servocell.cell.cli.arm").add_parser("jump")


def test_building_the_parser_imports_no_heavy_dependency():
    heavy = ("cv2", "zenoh", "rtde_control", "rtde_receive", "matplotlib", "scipy")
    code = ("import sys; from servocell.cell.cli import build_parser; build_parser(); "
            f"print([m for m in {heavy!r} if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


# --- the shared arguments ----------------------------------------------------------------------


def test_config_help_says_a_shipped_name_works_and_lists_them(capsys):
    with pytest.raises(SystemExit):
        main(["doctor", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "shipped" in text and shipped_configs() and all(name in text for name in shipped_configs())


def test_a_negative_first_value_parses():
    parser = build_parser()
    argv = ["sim", "points", "--start-translation", "-0.1,0.07,-0.08", "--start-rotation-deg", "-5,0,1e1",
            "--json", "x.json"]
    args = parser.parse_args(glue_negative_values(argv, parser))
    assert args.start_translation == (-0.1, 0.07, -0.08) and args.start_rotation_deg == (-5.0, 0.0, 10.0)
    args = parser.parse_args(glue_negative_values(["arm", "jog", "--host", "h", "--twist", "-0.02,0,0,0,0,-0.1",
                                                   "--seconds", "1", "--workspace-min", "-0.5,-0.5,0"], parser))
    assert args.twist == (-0.02, 0.0, 0.0, 0.0, 0.0, -0.1) and args.workspace_min == (-0.5, -0.5, 0.0)
    assert args.workspace_max == (1.0, 1.0, 1.2)  # the default, parsed too


def test_sim_points_runs_from_a_negative_start_and_writes_into_a_new_folder(tmp_path, capsys):
    out = tmp_path / "new" / "folder" / "run.json"
    code = main(["sim", "points", "--scenario", "pure_translation", "--start-translation", "-0.01,0.01,-0.02",
                 "--matching", "static", "--max-iterations", "3", "--json", str(out)])
    assert code == 1  # 3 frames: not converged, and it says so
    assert json.loads(out.read_text())["iterations"] == 3
    assert "NOT converged after 3 frames" in capsys.readouterr().out


@pytest.mark.parametrize("argv, option, why", [
    (["sim", "points", "--start-translation", "1,2"], "--start-translation", "three comma-separated numbers"),
    (["sim", "points", "--start-translation", "0,0,0,1"], "--start-translation", "three comma-separated numbers"),
    (["sim", "points", "--start-rotation-deg", "0,x,0"], "--start-rotation-deg", "three comma-separated numbers"),
    (["sim", "points", "--start-translation", "nan,0,0"], "--start-translation", "finite"),
    (["sim", "lines", "--start-rotation-deg", "-1,-inf,0"], "--start-rotation-deg", "finite"),
    (["sim", "lines", "--start-translation", "-inf,0,0"], "--start-translation", "finite"),
    (["arm", "jog", "--host", "h", "--seconds", "1", "--twist", "0,0,1e999,0,0,0"], "--twist", "finite"),
    (["arm", "jog", "--host", "h", "--seconds", "1", "--twist", "0,0,0.1"], "--twist", "six comma-separated"),
])
def test_a_wrong_vector_is_refused_naming_the_option(argv, option, why, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv + (["--json", str(tmp_path / "x.json")] if argv[0] == "sim" else []))
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert f"argument {option}: " in err and why in err
    assert not (tmp_path / "x.json").exists()


def test_vector_and_output_file_types(tmp_path):
    assert vector("X,Y")(" 1, -2.5") == (1.0, -2.5)
    with pytest.raises(argparse.ArgumentTypeError, match="X,Y: two"):
        vector("X,Y")("1")
    out = output_file(str(tmp_path / "a" / "b" / "c.png"))
    assert out == tmp_path / "a" / "b" / "c.png" and out.parent.is_dir() and not out.exists()
    with pytest.raises(argparse.ArgumentTypeError, match="is a directory"):
        output_file(str(tmp_path))


def test_report_and_plot_options_are_output_files(tmp_path):
    parser = build_parser()
    args = parser.parse_args(["run", "--report", str(tmp_path / "r" / "run.json"), "--config", "sim"])
    assert args.report == tmp_path / "r" / "run.json" and args.report.parent.is_dir()
    args = parser.parse_args(["sim", "lines", "--json", str(tmp_path / "j" / "l.json"),
                              "--plot", str(tmp_path / "p" / "l.png"), "--seed", "3", "--quiet"])
    assert (tmp_path / "j").is_dir() and (tmp_path / "p").is_dir() and args.seed == 3 and args.quiet


# --- logging -----------------------------------------------------------------------------------


def test_log_level_debug_puts_diagnostics_on_stderr_only(tmp_path, capsys):
    cfg = _no_node_cell(tmp_path)
    assert main(["--log-level", "debug", "doctor", "--config", str(cfg), "--timeout", "1"]) == 1
    out, err = capsys.readouterr()
    assert "FAIL laser" in out and "no_such_tty" in out  # the result, on stdout
    assert f"configuration {cfg}: {cfg}" in err and "checking the laser" in err  # debug, info
    assert "configuration" not in out and "checking" not in out
    # the default, info: what is being done, not the debug lines
    assert main(["doctor", "--config", str(cfg), "--timeout", "1"]) == 1
    out, err = capsys.readouterr()
    assert "FAIL laser" in out and "checking the laser" in err and "configuration" not in err
    # warning: no diagnostics at all; the result is still there
    assert main(["--log-level", "warning", "doctor", "--config", str(cfg), "--timeout", "1"]) == 1
    out, err = capsys.readouterr()
    assert "FAIL laser" in out and "checking" not in err


def test_a_config_error_still_goes_to_stderr_at_any_log_level(tmp_path, capsys):
    assert main(["--log-level", "error", "doctor", "--config", str(tmp_path / "missing.toml")]) == 2
    out, err = capsys.readouterr()
    assert out == "" and "no such configuration file" in err and "shipped configurations" in err


# --- the installed command, outside the checkout -----------------------------------------------


def test_console_script_works_outside_the_checkout(tmp_path):
    assert CONSOLE_SCRIPT.is_file(), "servocell is not installed in this environment"
    r = subprocess.run([str(CONSOLE_SCRIPT), "--version"], cwd=tmp_path, capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.strip() == f"servocell {version('servocell')}"
    _no_node_cell(tmp_path)
    r = subprocess.run([str(CONSOLE_SCRIPT), "--log-level", "debug", "doctor", "--config", "cell.toml",
                        "--timeout", "1"], cwd=tmp_path, capture_output=True, text=True)
    assert r.returncode == 1 and "FAIL laser" in r.stdout, r.stderr
    assert "configuration cell.toml" in r.stderr and "checking the laser" in r.stderr
    assert "checking" not in r.stdout
    # the shipped configurations are found from any folder
    r = subprocess.run([str(CONSOLE_SCRIPT), "doctor", "--config", "no-such-config"],
                       cwd=tmp_path, capture_output=True, text=True)
    assert r.returncode == 2 and all(name in r.stderr for name in shipped_configs())


@pytest.mark.parametrize("name", shipped_configs())
def test_every_shipped_config_by_its_name_from_any_folder(name, tmp_path, monkeypatch, caplog):
    monkeypatch.chdir(tmp_path)
    with caplog.at_level(logging.DEBUG, logger="servocell"):
        cfg = load_cell_config(name)
    assert cfg.cell.name and Path(cfg.source).name == f"{name}.toml" and Path(cfg.source).is_file()
    assert f"configuration {name}: {cfg.source}" in caplog.text
