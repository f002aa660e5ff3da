import pytest

from asap.cli import build_parser, main


def test_unknown_study_is_refused():
    with pytest.raises(SystemExit):
        build_parser().parse_args(["reproduce", "moon", "--out", "x"])


def test_identify_with_missing_data_is_a_clear_error(tmp_path, capsys):
    code = main(["identify", "fish", "--data", str(tmp_path / "nope"), "--out", str(tmp_path)])
    assert code == 2
    assert "asap: error" in capsys.readouterr().err


def test_glider_options_parse():
    args = build_parser().parse_args(
        ["reproduce", "glider", "--out", "d", "--quick", "--rate-limits", "0.005", "0.02"]
    )
    assert args.rate_limits == [0.005, 0.02] and args.quick
    assert args.orders is None  # each study's default: the paper's second order


def test_version_and_python_dash_m(capsys):
    import subprocess
    import sys

    import asap

    with pytest.raises(SystemExit) as done:
        main(["--version"])
    assert done.value.code == 0
    assert capsys.readouterr().out.strip() == f"asap {asap.__version__}"
    ran = subprocess.run([sys.executable, "-m", "asap", "--version"], capture_output=True,
                         text=True, check=False)
    assert ran.returncode == 0 and ran.stdout.strip() == f"asap {asap.__version__}"


def test_every_subcommand_describes_itself():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    for name, command in sub.choices.items():
        assert command.description, f"asap {name} has no description"
    assert "130 interrupted" in parser.epilog


def test_options_a_study_does_not_take_are_refused(tmp_path, capsys):
    assert main(["reproduce", "cart-pendulum", "--out", str(tmp_path), "--seeds", "3"]) == 2
    assert "--seeds does not apply to the cart-pendulum study" in capsys.readouterr().err
    assert not any(tmp_path.iterdir()), "nothing may be written before refusing"


def test_interrupt_exits_130_and_input_errors_exit_2(monkeypatch, tmp_path, capsys):
    from asap.studies import registry

    def interrupted(out, **kwargs):
        raise KeyboardInterrupt

    def unwritable(out, **kwargs):
        raise PermissionError(f"[Errno 13] Permission denied: '{out}'")

    for run, code, said in ((interrupted, 130, "interrupted"), (unwritable, 2, "denied")):
        study = registry.STUDIES["cart-pendulum"]
        monkeypatch.setitem(registry.STUDIES, "cart-pendulum",
                            registry.Study(study.name, study.summary, run, study.options))
        assert main(["reproduce", "cart-pendulum", "--out", str(tmp_path)]) == code
        assert said in capsys.readouterr().err


def test_a_rate_limit_for_two_inputs_given_once_is_refused_before_the_study(tmp_path, capsys):
    import time

    start = time.perf_counter()
    code = main(["reproduce", "glider", "--out", str(tmp_path / "g"), "--quick",
                 "--rate-limits", "0.005", "--no-progress"])
    assert code == 2 and time.perf_counter() - start < 20.0  # nothing was simulated
    assert "one rate per input ['rp1', 'm0']" in capsys.readouterr().err
    assert not (tmp_path / "g" / "metrics.json").exists()


def test_the_cart_pendulum_runs_the_orders_asked_for(monkeypatch, tmp_path):
    from asap.studies import cart_pendulum

    asked = {}

    def record(out_dir, *, orders=(1, 2), progress=True):
        asked["orders"] = tuple(orders)
        return {"runs": [], "saclib_reference": cart_pendulum.SACLIB, "wall_time_s": 0.0}

    monkeypatch.setattr(cart_pendulum, "run_cart_pendulum_study", record)
    monkeypatch.setattr(cart_pendulum, "markdown_summary", lambda summary: "table")
    assert main(["reproduce", "cart-pendulum", "--out", str(tmp_path), "--orders", "1"]) == 0
    assert asked["orders"] == (1,)


@pytest.mark.parametrize("command", [
    ["reproduce", "cart-pendulum", "--out", "{file}"],
    ["reproduce", "glider", "--quick", "--out", "{file}/under"],
    ["bench", "--quick", "--json", "{file}/bench.json"],
])
def test_an_output_that_cannot_be_written_is_refused_before_any_work(tmp_path, capsys, command):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    argv = [part.replace("{file}", str(blocker)) for part in command] + ["--no-progress"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "a-file" in err and "Traceback" not in err
