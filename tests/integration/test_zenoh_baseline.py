"""The bare 3-hop Zenoh relay that `exo bench` judges the full chain by: real processes."""

import pytest

from deploy.bench.zenoh_baseline import measure

pytestmark = pytest.mark.integration


@pytest.mark.parametrize("access_control", [False, True])
def test_every_sample_crosses_three_hops_and_its_latency_is_measured(access_control):
    # With access control, each hop is published by the identity that owns its key, so
    # the stack's rules let every sample through.
    result = measure(
        seconds=2.0, rate_hz=500.0, payload_bytes=58, warmup_s=0.5, access_control=access_control
    )
    assert result["access_control"] is access_control
    assert result["sent"] == 1250
    assert result["received"] == result["sent"]
    assert 0 < result["p50_us"] <= result["p99_us"] <= result["max_us"]
    # Three loopback hops within the same machine: well under a second.
    assert result["p50_us"] < 100_000
    assert result["cpu_us_per_sample"] > 0


def test_impossible_settings_are_refused():
    with pytest.raises(ValueError):
        measure(seconds=0.0)
    with pytest.raises(ValueError):
        measure(payload_bytes=4)
