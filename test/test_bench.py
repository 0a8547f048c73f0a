"""projfusion-bench helpers with analytic answers (the benchmark itself is a script, not a test)."""
from __future__ import annotations

import pytest

from ros2_projfusion.bench.network import arithmetic_floor_ms

STAGES = {"image_encoder": 20.0, "point_encoder": 8.0, "step_first": 7.0, "step": 6.0}
PEAK = {"fp32": 200.0, "bf16": 800.0}


def test_arithmetic_floor_per_precision_policy():
    total = 20.0 + 8.0 + 7.0 + 2 * 6.0  # GFLOP of a 3-step frame
    assert arithmetic_floor_ms(STAGES, "fp32", PEAK) == pytest.approx(total / 200.0 * 1e3)
    assert arithmetic_floor_ms(STAGES, "bf16-all", PEAK) == pytest.approx(total / 800.0 * 1e3)
    # "bf16": only the image encoder at the bf16 peak
    assert arithmetic_floor_ms(STAGES, "bf16", PEAK) == pytest.approx(
        (20.0 / 800.0 + (total - 20.0) / 200.0) * 1e3)
