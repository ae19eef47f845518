"""``homer bench policy``: the JSON it prints, measured on the cpu preset."""

from __future__ import annotations

import json

import pytest

from homer.cli import main as homer_main
from homer_policy.config import train_preset


@pytest.mark.slow
def test_bench_policy_times_training_in_the_presets_format_against_float32(capsys: pytest.CaptureFixture[str]) -> None:
    code = homer_main(
        ["bench", "policy", "--presets", "cpu", "--repeats", "2", "--train-steps", "2", "--train-threads", "1"]
    )
    assert code == 0
    report = json.loads(capsys.readouterr().out)
    cpu = report["presets"]["cpu"]
    assert cpu["keypose_predict_ms"]["p50"] > 0 and cpu["dense_chunk_ms"]["p50"] > 0
    dense, preset = cpu["dense_train"], train_preset("cpu", "dense")
    assert (dense["mixed_precision"], dense["channels_last"]) == (preset.mixed_precision, preset.channels_last)
    if preset.mixed_precision != "no" or preset.channels_last:
        assert dense["speedup_over_float32"] == pytest.approx(dense["steps_per_s"] / dense["float32_steps_per_s"])
    else:  # the preset is float32 in the default layout on this CPU: nothing to compare against
        assert "speedup_over_float32" not in dense
    keypose = cpu["keypose_train"]
    assert keypose["mixed_precision"] == "no" and "speedup_over_float32" not in keypose  # float32 already
    assert set(report["goals"]) >= {"cpu_keypose_met", "cpu_dense_met"}
