"""The NumPy live path equals the torch models, and the streaming features equal the
vectorised ones used for training."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

torch = pytest.importorskip("torch")

from exolink.scenario import load_scenario  # noqa: E402
from services.imu_bridge.datasets import generate_arrays  # noqa: E402
from services.phase.features import (  # noqa: E402
    INPUT_SETS,
    FeatureSpec,
    StreamingFeatures,
    leg_features,
)
from services.phase.models import PhaseCNN, PhaseLSTM  # noqa: E402
from services.phase.numpy_models import StreamingLSTM, WindowCNN  # noqa: E402
from services.phase.torch_reference import raw_outputs  # noqa: E402


def _weights(model: torch.nn.Module) -> dict[str, np.ndarray]:
    return {k: v.detach().numpy().astype(np.float32) for k, v in model.state_dict().items()}


@settings(max_examples=5, deadline=None)
@given(seed=st.integers(0, 10_000), n_inputs=st.integers(1, 14), head=st.sampled_from(
    ["cossin", "phase"]), scale=st.floats(0.1, 3.0))
def test_streaming_lstm_equals_torch(seed: int, n_inputs: int, head: str, scale: float) -> None:
    torch.manual_seed(seed)
    model = PhaseLSTM(n_inputs, head).eval()
    x = np.random.default_rng(seed).normal(0.0, scale, size=(100, n_inputs))
    expected = raw_outputs(model, x)
    net = StreamingLSTM(_weights(model))
    got = np.stack([net.step(row) for row in x])
    np.testing.assert_allclose(got, expected, atol=1e-5, rtol=0)


@settings(max_examples=5, deadline=None)
@given(seed=st.integers(0, 10_000), n_inputs=st.integers(1, 14),
       window=st.sampled_from([7, 10, 13, 20]), scale=st.floats(0.1, 3.0))
def test_window_cnn_equals_torch(seed: int, n_inputs: int, window: int, scale: float) -> None:
    torch.manual_seed(seed)
    model = PhaseCNN(n_inputs, window).eval()
    x = np.random.default_rng(seed).normal(0.0, scale, size=(40, n_inputs))
    expected = raw_outputs(model, x)  # zero-padded windows ending at every frame
    net = WindowCNN(_weights(model), window)
    got = np.stack([net.step(row) for row in x])
    np.testing.assert_allclose(got, expected, atol=1e-5, rtol=0)


@pytest.mark.parametrize("input_set", sorted(INPUT_SETS))
def test_streaming_features_equal_vectorised(input_set: str) -> None:
    spec = FeatureSpec(input_set=input_set)
    arrays = generate_arrays(load_scenario("abrupt-stop"), seed=3, duration_s=4.0)
    expected = leg_features(arrays, "left", spec)
    stream = StreamingFeatures(spec)
    rows = []
    for i in range(len(arrays["t_s"])):
        frame = {seg: (arrays[f"left_{seg}_gyro"][i].astype(float),
                       arrays[f"left_{seg}_accel"][i].astype(float)) for seg in spec.segments}
        row = stream.update(frame)
        if row is not None:
            rows.append(row)
    np.testing.assert_allclose(np.stack(rows), expected, atol=1e-9, rtol=0)


def test_pitch_feature_tracks_the_true_segment_pitch() -> None:
    spec = FeatureSpec()
    arrays = generate_arrays(load_scenario("walk-1.0"), seed=4, duration_s=12.0)
    feats = leg_features(arrays, "right", spec)
    idx = np.arange(len(feats)) * spec.decimation + spec.decimation - 1
    channels = list(spec.channels)
    for seg in ("thigh", "shank"):
        est = feats[:, channels.index(f"{seg}_angle")]
        true = arrays[f"right_{seg}_angle_rad"][idx]
        late = slice(len(est) // 2, None)  # after the filter has settled
        assert np.corrcoef(est[late], true[late])[0, 1] > 0.98
