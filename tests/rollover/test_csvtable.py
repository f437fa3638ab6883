"""rollover.csvtable: the one CSV reader of the calibration files, `rig car roll-decay`'s trace and sim's
steering profiles; each bad input one line naming the file, the line, the column, the value and what was expected."""
import math

import pytest

from rollover.csvtable import CsvError, read_table
from rollover.errors import InputError
from rollover.settings import ConfigError


def _csv(tmp_path, text, name="m.csv"):
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def _says(exc_info, *parts):
    text = str(exc_info.value)
    assert "\n" not in text and isinstance(exc_info.value, (ConfigError, InputError, ValueError))
    for part in parts:
        assert part in text, (part, text)


def test_a_table_reads_its_rows_with_the_file_s_own_line_numbers(tmp_path):
    path = _csv(tmp_path, " t_s , roll_rad \n0, 0.5\n\n1,-0.25\n")
    table = read_table(path, ("t_s", "roll_rad"))
    assert table.header == ("t_s", "roll_rad")
    assert [r.line for r in table.rows] == [2, 4]          # the blank line keeps its number
    assert table.column("roll_rad") == (0.5, -0.25)
    assert table.has("t_s") and not table.has("x")


def test_a_missing_file_is_named_with_what_was_expected(tmp_path):
    with pytest.raises(CsvError) as exc:
        read_table(tmp_path / "none.csv", what="a roll trace")
    _says(exc, str(tmp_path / "none.csv"), "no such file; expected a roll trace")


def test_a_file_that_is_not_utf8_or_not_csv_is_named(tmp_path):
    path = tmp_path / "latin1.csv"
    path.write_bytes("t_s,angle_°\n0,1\n".encode("latin-1"))
    with pytest.raises(CsvError) as exc:
        read_table(path)
    _says(exc, str(path), "not UTF-8 text")
    path = _csv(tmp_path, 't_s,x\n0,"1\n', "quote.csv")
    with pytest.raises(CsvError) as exc:
        read_table(path)
    _says(exc, str(path), "not CSV")
    with pytest.raises(CsvError) as exc:
        read_table(tmp_path)
    _says(exc, str(tmp_path), "cannot read")


@pytest.mark.parametrize("text, says", [
    ("", "empty; expected"),
    ("\n\n", "empty; expected"),
    ("t_s,roll\n0,1\n", "no column 'roll_rad'; the header has t_s, roll"),
    ("t_s,roll_rad,t_s\n0,1,2\n", "line 1: column 't_s' twice in the header"),
    ("t_s,roll_rad\n0,1\n1,2,3\n", "line 3: '1,2,3' has 3 fields; expected 2 (t_s,roll_rad)"),
    ("t_s,roll_rad\n0\n", "line 2: '0' has 1 fields; expected 2"),
    ("t_s,roll_rad\n", "0 data rows; expected at least 1 after the header"),
])
def test_a_bad_layout_is_one_line_naming_the_file_and_the_line(tmp_path, text, says):
    path = _csv(tmp_path, text)
    with pytest.raises(CsvError) as exc:
        read_table(path, ("t_s", "roll_rad"))
    _says(exc, str(path), says)


def test_an_exact_header_must_be_the_columns_in_order(tmp_path):
    path = _csv(tmp_path, "steer_rad,t_s\n0,0\n1,0.1\n")
    assert read_table(path, ("t_s", "steer_rad")).header == ("steer_rad", "t_s")
    with pytest.raises(CsvError) as exc:
        read_table(path, ("t_s", "steer_rad"), exact=True)
    _says(exc, "line 1: header 'steer_rad,t_s'; expected t_s,steer_rad")


@pytest.mark.parametrize("cell, says", [
    ("x", "line 2, column 'v': expected a number, got 'x'"),
    ("", "line 2, column 'v': expected a number, got ''"),
    ("nan", "line 2, column 'v': expected a finite number, got 'nan'"),
    ("-inf", "line 2, column 'v': expected a finite number, got '-inf'"),
    ("1.5", "line 2, column 'v': expected 0..1, got '1.5'"),
])
def test_a_bad_number_names_the_file_line_column_and_value(tmp_path, cell, says):
    path = _csv(tmp_path, f"k,v\na,{cell}\n")
    table = read_table(path, ("k", "v"))
    with pytest.raises(CsvError) as exc:
        table.number(table.rows[0], "v", 0.0, 1.0)
    _says(exc, str(path), says)


def test_infinity_is_taken_only_where_allowed_and_an_absent_column_is_named(tmp_path):
    path = _csv(tmp_path, "radius_m\ninf\n")
    table = read_table(path)
    assert table.number(table.rows[0], "radius_m", allow_inf=True) == math.inf
    with pytest.raises(CsvError) as exc:
        table.number(table.rows[0], "angle_deg")
    _says(exc, "no column 'angle_deg'; the header has radius_m")


def test_the_three_readers_give_the_same_line_for_the_same_bad_number(tmp_path, capsys):
    """The calibration files, `rig car roll-decay` and sim's steering profile read through the one reader."""
    import sim
    from rig.cli import main
    from rig.hil.calibrate import read_csv
    path = _csv(tmp_path, "t_s,steer_rad\n0,0\n1,0.1x\n", "p.csv")
    says = f"{path}: line 3, column 'steer_rad': expected a number, got '0.1x'"
    table = read_csv(path)
    with pytest.raises(CsvError) as exc:
        table.column("steer_rad")
    assert str(exc.value) == says
    with pytest.raises(sim.ManeuverError) as err:
        sim.steering_from_csv(path, sim.load_preset("scale10"), 4.0)
    assert str(err.value) == says
    assert main(["car", "roll-decay", str(path), "--time-column", "t_s", "--column", "steer_rad",
                 "--car", "scale10"]) == 2
    assert says in capsys.readouterr().err
