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
    assert args.rate_limits == [0.005, 0.02] and args.quick and args.orders == [2]
