"""The command line: conventions, exit codes, errors without tracebacks, batch, signals."""
from __future__ import annotations

import json
import os
import resource
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import laspy
import numpy as np
import pytest

from pcstream import __version__
from pcstream.cli import main
from pcstream.testing import default_sigint

PCSTREAM = [sys.executable, "-c", "import sys; from pcstream.cli import main; sys.exit(main())"]


def run_cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line_error(err: str, *needles: str) -> None:
    lines = [line for line in err.splitlines() if line.startswith("pcstream: error") or line.startswith("pcstream: failed")]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for needle in needles:
        assert needle in lines[0], err


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0
    assert __version__ in capsys.readouterr().out


def test_usage_error_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["convert"])
    assert exit_info.value.code == 2


@pytest.mark.parametrize("name", ["missing.las", "missing.ply"])
def test_missing_file(capsys: pytest.CaptureFixture[str], tmp_path: Path, name: str) -> None:
    code, _, err = run_cli(capsys, "info", str(tmp_path / name))
    assert code == 2
    assert_one_line_error(err, name, "no such file")


def test_directory_as_input(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    (tmp_path / "cloud.las").mkdir()
    code, _, err = run_cli(capsys, "info", str(tmp_path / "cloud.las"))
    assert code == 2
    assert_one_line_error(err, "directory")


def test_unknown_extension(capsys: pytest.CaptureFixture[str], shared, tmp_path: Path) -> None:
    code, _, err = run_cli(capsys, "convert", str(shared("las", "simple.las")), "-o", str(tmp_path / "out.xyzw"))
    assert code == 2
    assert_one_line_error(err, "unknown extension")
    assert not list(tmp_path.iterdir())


def test_output_equal_to_input_is_refused(capsys: pytest.CaptureFixture[str], shared, tmp_path: Path) -> None:
    src = tmp_path / "simple.las"
    shutil.copy(shared("las", "simple.las"), src)
    before = src.read_bytes()
    code, _, err = run_cli(capsys, "convert", str(src), "-o", str(src))
    assert code == 2
    assert_one_line_error(err, "input")
    assert src.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["simple.las"]


def test_output_directory_missing(capsys: pytest.CaptureFixture[str], shared, tmp_path: Path) -> None:
    code, _, err = run_cli(capsys, "convert", str(shared("las", "simple.las")), "-o", str(tmp_path / "no" / "out.laz"))
    assert code == 2
    assert_one_line_error(err, "does not exist")


def test_convert_and_info(capsys: pytest.CaptureFixture[str], shared, tmp_path: Path) -> None:
    out = tmp_path / "simple.laz"
    code, _, _ = run_cli(capsys, "convert", "-q", str(shared("las", "simple.las")), "-o", str(out), "--chunk-size", "333")
    assert code == 0
    assert laspy.read(out).header.point_count == 1065
    code, stdout, _ = run_cli(capsys, "info", "--json", str(out))
    assert code == 0
    (described,) = json.loads(stdout)
    assert described["count"] == 1065 and described["format"] == "laz"


def test_config_file_and_override(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    config = tmp_path / "pcstream.toml"
    config.write_text("chunk_size = 5000\n[convert]\nmemory = '1GiB'\nfloat32 = true\n")
    code, stdout, _ = run_cli(capsys, "convert", "a.las", "-o", "b.laz", "--config", str(config),
                              "--chunk-size", "7", "--print-config")
    assert code == 0
    merged = json.loads(stdout)
    assert (merged["chunk_size"], merged["memory"], merged["float32"]) == (7, "1GiB", True)


def test_denoise_and_upsample_read_the_run_table_under_their_own(capsys: pytest.CaptureFixture[str],
                                                                 tmp_path: Path) -> None:
    config = tmp_path / "pcstream.toml"
    config.write_text("[run]\nsensor_origin = [1, 2, 3]\nstages = ['tpdn', 'punet']\nmemory = '3GiB'\n"
                      "[denoise]\nmemory = '2GiB'\n[convert]\nfloat32 = true\n")
    code, stdout, _ = run_cli(capsys, "denoise", "a.pcd", "-o", "b.pcd", "--config", str(config), "--print-config")
    merged = json.loads(stdout)
    assert code == 0 and merged["sensor_origin"] == [1, 2, 3] and merged["memory"] == "2GiB"
    assert "stages" not in merged and "float32" not in merged  # denoise fixes its stages
    code, stdout, _ = run_cli(capsys, "run", "a.pcd", "-o", "b.pcd", "--config", str(config), "--print-config")
    assert code == 0 and json.loads(stdout)["memory"] == "3GiB"


@pytest.mark.parametrize("text, needle", [("bogus = 1\n", "bogus: not an option of 'convert'"), ("chunk_size = \n", "not valid TOML"),
                                          ("[runn]\nmemory = '1GiB'\n", "unknown table(s) [runn]")])
def test_bad_config(capsys: pytest.CaptureFixture[str], tmp_path: Path, text: str, needle: str) -> None:
    config = tmp_path / "bad.toml"
    config.write_text(text)
    code, _, err = run_cli(capsys, "convert", "a.las", "-o", "b.laz", "--config", str(config))
    assert code == 2
    assert_one_line_error(err, needle)


def test_batch_directory_with_a_corrupt_file(capsys: pytest.CaptureFixture[str], shared, tmp_path: Path) -> None:
    src = tmp_path / "in"
    src.mkdir()
    for name, copy in [("simple.las", "simple.las"), ("simple.laz", "simple_copy.laz"),
                       ("vegetation_1_3.las", "vegetation_1_3.las"), ("test1_4.las", "test1_4.las")]:
        shutil.copy(shared("las", name), src / copy)
    (src / "corrupt.las").write_bytes(b"LASF" + b"\x00" * 50)
    out = tmp_path / "out"
    out.mkdir()
    code, _, _ = run_cli(capsys, "convert", "-q", str(src), "-o", str(out), "--format", "laz", "--memory", "1GiB")
    assert code == 1
    manifest = {Path(r["input"]).name: r for r in json.loads((out / "manifest.json").read_text())["files"]}
    assert manifest["corrupt.las"]["status"] == "failed" and "corrupt.las" in manifest["corrupt.las"]["error"]
    assert {n for n, r in manifest.items() if r["status"] == "ok"} == {
        "simple.las", "simple_copy.laz", "vegetation_1_3.las", "test1_4.las"}
    assert laspy.read(out / "vegetation_1_3.laz").header.point_count == 10683
    assert not (out / "corrupt.laz").exists()
    code, _, _ = run_cli(capsys, "convert", "-q", str(src), "-o", str(out), "--format", "laz")
    rerun = {Path(r["input"]).name: r["status"] for r in json.loads((out / "manifest.json").read_text())["files"]}
    assert code == 1
    assert rerun == {"corrupt.las": "failed", "simple.las": "skipped", "simple_copy.laz": "skipped",
                     "vegetation_1_3.las": "skipped", "test1_4.las": "skipped"}


def test_nan_coordinates_refused_or_dropped(capsys: pytest.CaptureFixture[str], shared, tmp_path: Path) -> None:
    scan = shared("scans", "table_scene_mug_stereo_textured.pcd")
    code, _, err = run_cli(capsys, "convert", "-q", str(scan), "-o", str(tmp_path / "mug.las"))
    assert code == 2
    assert_one_line_error(err, "NaN")
    assert not list(tmp_path.iterdir())
    code, _, _ = run_cli(capsys, "convert", "-q", str(scan), "-o", str(tmp_path / "mug.las"), "--drop-invalid")
    assert code == 0
    las = laspy.read(tmp_path / "mug.las")
    assert 0 < las.header.point_count < 640 * 480
    assert np.isfinite(las.x).all()


def test_disk_full_leaves_nothing(shared, tmp_path: Path) -> None:
    def limit_file_size() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, 200_000))

    out = tmp_path / "autzen.las"
    proc = subprocess.run(PCSTREAM + ["convert", "-q", str(shared("las", "autzen_trim.laz")), "-o", str(out)],
                          preexec_fn=limit_file_size, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    assert not list(tmp_path.iterdir())


def test_ctrl_c_mid_convert_leaves_nothing(shared, tmp_path: Path) -> None:
    out = tmp_path / "big.ply"
    src = shared("las", "las_with_several_extra_byte_bloc.laz")
    proc = subprocess.Popen(PCSTREAM + ["convert", "-q", str(src), "-o", str(out), "--chunk-size", "2000"],
                            stderr=subprocess.PIPE, text=True, preexec_fn=default_sigint)
    deadline = time.monotonic() + 60
    while not list(tmp_path.glob(".*.partial")) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    assert not list(tmp_path.iterdir())


def test_installed_package_is_tested() -> None:
    """Under `make test`, pytest must exercise the installed wheel, not the checkout."""
    if os.environ.get("PCSTREAM_EXPECT_INSTALLED") != "1":
        pytest.skip("only meaningful under scripts/test.sh, which installs the wheel")
    import pcstream

    assert "site-packages" in pcstream.__file__


def test_convert_in_out_positional_like_pdal_translate(capsys: pytest.CaptureFixture[str], shared,
                                                       tmp_path: Path) -> None:
    src = shared("las", "simple.las")
    code, _, err = run_cli(capsys, "convert", str(src), str(tmp_path / "a.laz"), "-q")
    assert code == 0, err
    assert np.array_equal(laspy.read(tmp_path / "a.laz").X, laspy.read(src).X)
    code, _, err = run_cli(capsys, "convert", str(src), str(tmp_path / "a.laz"), "-q")  # never replaces a file
    assert code == 2
    assert_one_line_error(err, "a.laz: exists", "-o")
    code, _, err = run_cli(capsys, "convert", str(src), "-q")
    assert code == 2
    assert_one_line_error(err, "convert IN OUT")


def test_stages_lists_every_stage_option_with_default_and_unit(capsys: pytest.CaptureFixture[str]) -> None:
    from pcstream.stages import get_stage, stage_names

    code, out, _ = run_cli(capsys, "stages")
    assert code == 0
    for name in stage_names():
        assert f"\n{name}\n" in f"\n{out}"
        for key in get_stage(name).options:
            assert f"{name}.{key} (default" in out
    assert "DATASET SPACINGS" in out  # radius's unit, unlike PDAL's and Open3D's
    code, out, _ = run_cli(capsys, "stages", "--json")
    stages = json.loads(out)
    assert set(stages) == set(stage_names()) and stages["sor"]["options"]["k"]["default"] == 20
    assert stages["sor"]["aliases"] == {"mean_k": "k", "nb_neighbors": "k", "multiplier": "std_ratio"}


def test_help_shows_the_valid_values(capsys: pytest.CaptureFixture[str]) -> None:
    from pcstream.stages import stage_names

    with pytest.raises(SystemExit):
        main(["run", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "{drop,classify,withhold}" in out and "{global,tile}" in out
    assert ", ".join(stage_names()) in out
    with pytest.raises(SystemExit):
        main(["--help"])
    assert "Exit codes" in capsys.readouterr().out


def test_pdal_and_open3d_option_names_are_accepted(capsys: pytest.CaptureFixture[str], shared,
                                                   tmp_path: Path) -> None:
    src = shared("las", "simple.las")
    for name, flags in (("pdal", ["sor.mean_k=8", "sor.multiplier=3"]), ("own", ["sor.k=8", "sor.std_ratio=3"])):
        argv = ["denoise", str(src), "-o", str(tmp_path / f"{name}.las"), "--method", "sor", "-q", "--scheduler", "sync"]
        for flag in flags:
            argv += ["--stage-option", flag]
        assert run_cli(capsys, *argv)[0] == 0
    assert (tmp_path / "pdal.las").read_bytes() == (tmp_path / "own.las").read_bytes()
    code, _, err = run_cli(capsys, "denoise", str(src), "-o", str(tmp_path / "x.las"), "--method", "sor",
                           "--stage-option", "sor.k=3", "--stage-option", "sor.mean_k=4")
    assert code == 2
    assert_one_line_error(err, "sor.k is given twice")
    assert not (tmp_path / "x.las").exists()


@pytest.mark.parametrize("argv, extra", [
    (["upsample", "{src}", "-o", "{out}/u.laz"], "upsample"),
    (["run", "{src}", "-o", "{out}/r.laz", "--stages", "tpdn,punet"], "upsample"),
    (["convert", "{src}", "{out}/p.parquet"], "parquet"),
    (["mesh", "{src}", "-o", "{out}/m.ply"], "eval"),
])
def test_a_missing_extra_is_named_exit_2_nothing_written(shared, tmp_path: Path, argv: list[str], extra: str) -> None:
    module = {"upsample": "torch", "parquet": "pyarrow", "eval": "open3d"}[extra]
    src = shared("las", "simple.las")
    hide = f"import sys; sys.modules[{module!r}] = None; from pcstream.cli import main; sys.exit(main())"
    done = subprocess.run([sys.executable, "-c", hide, *(a.format(src=src, out=tmp_path) for a in argv)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 2, done.stderr
    assert_one_line_error(done.stderr, f"pip install 'pcstream[{extra}]'", module)
    assert list(tmp_path.iterdir()) == []


def test_python_dash_m_pcstream_runs_the_command() -> None:
    done = subprocess.run([sys.executable, "-m", "pcstream", "--version"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and done.stdout.strip() == f"pcstream {__version__}"


@pytest.mark.parametrize("table, key_value, expected", [
    ("[run]", "scheduler = 5", "scheduler: expected text, got int"),
    ("[run]", "memory = [1, 2]", "memory: expected int or text, got a list"),
    ("[run]", 'classes = "2,x"', "classes: expected int, got text at [1]"),
    ("[run]", "stage_options = 3", "stage_options: expected a table"),
    ("[run]", 'dedup_tolerance = "a"', "dedup_tolerance: expected float, got text"),
    ("[run]", 'quiet = "yes"', "quiet: expected bool, got text"),
    ("[run]", "workers = -1", "workers: expected a positive integer"),
    ("[run]", 'noise_action = "burn"', "noise_action: expected one of drop, classify, withhold"),
    ("[convert]", 'offset = "middle"', "offset: expected one of none, auto"),
    ("[convert]", "chunk_size = 1.5", "chunk_size: expected int, got float"),
    ("top level", "verbose = true", "verbose: expected int, got bool"),
])
def test_a_bad_config_value_names_the_file_table_and_key(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                                         table: str, key_value: str, expected: str) -> None:
    config = tmp_path / "bad.toml"
    config.write_text(f"{key_value}\n" if table == "top level" else f"{table}\n{key_value}\n")
    command = "convert" if table == "[convert]" else "run"
    code, _, err = run_cli(capsys, command, "in.las", "-o", str(tmp_path / "out.las"), "--config", str(config))
    assert code == 2
    assert_one_line_error(err, f"{config}: {table}: {expected}")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.toml"]


def test_the_same_values_are_valid_on_the_command_line_and_in_toml(capsys: pytest.CaptureFixture[str],
                                                                    tmp_path: Path) -> None:
    config = tmp_path / "good.toml"
    config.write_text('[run]\nclasses = "2,6"\nmemory = "2GiB"\nnoise_action = "classify"\nworkers = 2\n')
    code, toml_out, _ = run_cli(capsys, "run", "in.las", "-o", "o.las", "--config", str(config), "--print-config")
    assert code == 0
    code, cli_out, _ = run_cli(capsys, "run", "in.las", "-o", "o.las", "--classes", "2,6", "--memory", "2GiB",
                               "--noise-action", "classify", "--workers", "2", "--print-config")
    from pcstream.engine.options import RunOptions

    keys = ("classes", "memory", "noise_action", "workers")
    from_toml, from_cli = json.loads(toml_out), json.loads(cli_out)
    assert RunOptions(**{k: from_toml[k] for k in keys}) == RunOptions(**{k: from_cli[k] for k in keys})


def test_every_pass_over_the_tiles_has_a_bar_in_points(capsys: pytest.CaptureFixture[str], shared,
                                                       tmp_path: Path) -> None:
    code, _, err = run_cli(capsys, "denoise", str(shared("las", "autzen_trim.laz")), "-o", str(tmp_path / "d.laz"),
                           "--scheduler", "sync", "--tile-points", "30000")
    assert code == 0, err
    for label in ("tiling", "spacing", "tpdn statistic", "smooth statistic", "tiles", "stitching"):
        assert any(line.startswith(label + " ") for line in err.splitlines()), (label, err)
    assert "tiles/s" not in next(line for line in err.splitlines() if line.startswith("tiles "))  # points per second
    assert "task-seconds" in err and "wall seconds:" in err
