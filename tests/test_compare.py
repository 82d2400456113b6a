from __future__ import annotations

import math

import pandas as pd
import pytest

from demcal.core.errors import DemcalError
from demcal.diagnosis.compare import comparison_table, load_measurements

RESULTS = pd.DataFrame({
    "run_id": list("abcdefg"),
    "status": ["done", "done", "done", "failed", "done", "done", "done"],
    "lift_speed": [0.05, 0.05, 0.05, 0.05, 0.1, 0.1, 0.1],
    "repose_angle_deg": [30.0, 32.0, 34.0, 99.0, 25.0, 26.0, 27.0],
})


def test_comparison_per_condition_uses_done_runs_only(tmp_path):
    path = tmp_path / "m.csv"
    path.write_text("experiment,lift_speed,replicate,response,value\n"
                    "repose,0.05,1,repose_angle_deg,38\nrepose,0.05,2,repose_angle_deg,40\n"
                    "repose,0.1,1,repose_angle_deg,30\nbending,0.1,1,repose_angle_deg,1\n")
    meas = load_measurements(path, "repose", ["lift_speed"], ["repose_angle_deg"])
    table = comparison_table(RESULTS, meas)
    slow = table[table["lift_speed"] == 0.05].iloc[0]
    assert slow["sim_n"] == 3 and slow["sim_mean"] == 32.0  # the failed run's 99 is not used
    assert slow["sim_se"] == pytest.approx(2.0 / math.sqrt(3))
    assert slow["meas_mean"] == 39.0 and slow["meas_se"] == pytest.approx(1.0)
    assert slow["difference"] == -7.0
    assert slow["z_score"] == pytest.approx(-7.0 / math.sqrt(4 / 3 + 1))
    fast = table[table["lift_speed"] == 0.1].iloc[0]
    assert fast["meas_n"] == 1 and math.isnan(fast["meas_se"])
    assert fast["z_score"] == pytest.approx(-4.0 / (1 / math.sqrt(3)))


@pytest.mark.parametrize(("text", "message"), [
    ("experiment,replicate,value\nrepose,1,3\n", "missing column 'response'"),
    ("experiment,speed,replicate,response,value\nrepose,1,1,repose_angle_deg,3\n", "'speed' is not a condition"),
    ("experiment,replicate,response,value\nrepose,1,angle,3\n", "unknown response 'angle'"),
    ("experiment,replicate,response,value\nrepose,1,repose_angle_deg,abc\n", "line 2 value: not a finite number"),
    ("experiment,replicate,response,value\nbending,1,repose_angle_deg,3\n", "no rows for experiment"),
])
def test_bad_measurement_files(tmp_path, text, message):
    path = tmp_path / "m.csv"
    path.write_text(text)
    with pytest.raises(DemcalError, match=message):
        load_measurements(path, "repose", ["lift_speed"], ["repose_angle_deg"])
