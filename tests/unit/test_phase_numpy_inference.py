"""The NumPy live path equals the torch models, and the streaming features equal the
vectorised ones used for training."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

torch = pytest.importorskip("torch")

from exolink.errors import ConfigError  # noqa: E402
from exolink.scenario import load_scenario  # noqa: E402
from gaitsim.datasets import generate_arrays  # noqa: E402
from offline.phase.models import PhaseCNN, PhaseLSTM  # noqa: E402
from offline.phase.torch_reference import raw_outputs  # noqa: E402
from services.phase.features import (  # noqa: E402
    INPUT_SETS,
    FeatureSpec,
    StreamingFeatures,
    leg_features,
)
from services.phase.model_bundle import load_bundle, save_bundle  # noqa: E402
from services.phase.numpy_models import (  # noqa: E402
    StreamingLSTM,
    WindowCNN,
    merge_lstm_members,
)


def _weights(model: torch.nn.Module) -> dict[str, np.ndarray]:
    return {k: v.detach().numpy().astype(np.float32) for k, v in model.state_dict().items()}


@settings(max_examples=5, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    n_inputs=st.integers(1, 14),
    head=st.sampled_from(["cossin", "phase"]),
    scale=st.floats(0.1, 3.0),
)
def test_streaming_lstm_equals_torch(seed: int, n_inputs: int, head: str, scale: float) -> None:
    torch.manual_seed(seed)
    model = PhaseLSTM(n_inputs, head).eval()
    x = np.random.default_rng(seed).normal(0.0, scale, size=(100, n_inputs))
    expected = raw_outputs(model, x)
    net = StreamingLSTM(_weights(model))
    got = np.stack([net.step(row) for row in x])
    np.testing.assert_allclose(got, expected, atol=1e-5, rtol=0)


@settings(max_examples=5, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    n_inputs=st.integers(1, 14),
    window=st.sampled_from([7, 10, 13, 20]),
    scale=st.floats(0.1, 3.0),
)
def test_window_cnn_equals_torch(seed: int, n_inputs: int, window: int, scale: float) -> None:
    torch.manual_seed(seed)
    model = PhaseCNN(n_inputs, window).eval()
    x = np.random.default_rng(seed).normal(0.0, scale, size=(40, n_inputs))
    expected = raw_outputs(model, x)  # windows ending at every frame, first frame repeated
    net = WindowCNN(_weights(model), window)
    got = np.stack([net.step(row) for row in x])
    np.testing.assert_allclose(got, expected, atol=1e-5, rtol=0)


@settings(max_examples=5, deadline=None)
@given(seed=st.integers(0, 10_000), window=st.sampled_from([7, 20]))
def test_window_cnn_starts_as_if_the_first_pose_had_been_held(seed: int, window: int) -> None:
    torch.manual_seed(seed)
    model = PhaseCNN(8, window).eval()
    pose, moving = np.random.default_rng(seed).normal(size=(2, 8))
    net = WindowCNN(_weights(model), window)
    first = net.step(pose)
    held = WindowCNN(_weights(model), window)
    for _ in range(window):
        full = held.step(pose)
    np.testing.assert_allclose(first, full, atol=1e-12, rtol=0)
    # The next frame enters as in any full window; after reset() the ring refills.
    np.testing.assert_allclose(net.step(moving), held.step(moving), atol=1e-12, rtol=0)
    net.reset()
    np.testing.assert_allclose(
        net.step(moving), WindowCNN(_weights(model), window).step(moving), atol=1e-12, rtol=0
    )


@settings(max_examples=5, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    n_inputs=st.integers(1, 14),
    members=st.integers(2, 4),
    head=st.sampled_from(["cossin", "phase"]),
)
def test_merged_lstm_ensemble_is_the_mean_of_its_torch_members(
    seed: int, n_inputs: int, members: int, head: str
) -> None:
    torch.manual_seed(seed)
    models = [PhaseLSTM(n_inputs, head).eval() for _ in range(members)]
    x = np.random.default_rng(seed).normal(0.0, 1.5, size=(100, n_inputs))
    expected = np.mean([raw_outputs(m, x) for m in models], axis=0)
    net = StreamingLSTM(merge_lstm_members([_weights(m) for m in models]))
    assert net.hidden == members * models[0].lstm.hidden_size
    got = np.stack([net.step(row) for row in x])
    np.testing.assert_allclose(got, expected, atol=1e-5, rtol=0)
    # A member alone is not the ensemble, so the check above can tell them apart.
    assert np.abs(raw_outputs(models[0], x) - expected).max() > 1e-3


@settings(max_examples=5, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    n_inputs=st.integers(1, 14),
    members=st.integers(2, 4),
    window=st.sampled_from([7, 20]),
)
def test_batched_cnn_ensemble_is_the_mean_of_its_torch_members(
    seed: int, n_inputs: int, members: int, window: int
) -> None:
    torch.manual_seed(seed)
    models = [PhaseCNN(n_inputs, window).eval() for _ in range(members)]
    x = np.random.default_rng(seed).normal(0.0, 1.5, size=(40, n_inputs))
    expected = np.mean([raw_outputs(m, x) for m in models], axis=0)
    net = WindowCNN([_weights(m) for m in models], window)
    got = np.stack([net.step(row) for row in x])
    np.testing.assert_allclose(got, expected, atol=1e-5, rtol=0)


def test_an_ensemble_bundle_round_trips_its_members_best_first(tmp_path) -> None:
    from offline.phase.train_pipeline import _bundle_arrays
    from offline.phase.training import TrainResult

    torch.manual_seed(0)
    results = [
        TrainResult(
            model=PhaseLSTM(8, "cossin"),
            norm_mean=np.zeros(8),
            norm_std=np.ones(8),
            epochs=1,
            best_val_loss=0.1 * (k + 1),
            stop_reason="test",
            train_seconds=0.0,
        )
        for k in range(3)
    ]
    card = {
        "architecture": {"model": "lstm", "head": "cossin", "ensemble_members": 3},
        "features": FeatureSpec().to_dict(),
    }
    bundle = load_bundle(save_bundle(tmp_path / "e.npz", _bundle_arrays(results), card))
    assert len(bundle.members) == 3
    for k, result in enumerate(results):
        for name, value in result.model.state_dict().items():
            np.testing.assert_array_equal(bundle.members[k][name], value.numpy())
    two = bundle.first(2)
    assert len(two.members) == 2 and np.array_equal(two.norm_std, bundle.norm_std)
    np.testing.assert_array_equal(two.members[1]["fc.weight"], bundle.members[1]["fc.weight"])
    with pytest.raises(ConfigError, match="3 member"):
        bundle.first(4)
    # Members trained on different normalisations cannot be averaged.
    results[1] = TrainResult(
        model=results[1].model,
        norm_mean=np.ones(8),
        norm_std=np.ones(8),
        epochs=1,
        best_val_loss=0.2,
        stop_reason="test",
        train_seconds=0.0,
    )
    with pytest.raises(ValueError, match="normalisation"):
        _bundle_arrays(results)


@pytest.mark.parametrize("input_set", sorted(INPUT_SETS))
def test_streaming_features_equal_vectorised(input_set: str) -> None:
    spec = FeatureSpec(input_set=input_set)
    arrays = generate_arrays(load_scenario("abrupt-stop"), seed=3, duration_s=4.0)
    expected = leg_features(arrays, "left", spec)
    stream = StreamingFeatures(spec)
    rows = []
    for i in range(len(arrays["t_s"])):
        frame = {
            seg: (
                arrays[f"left_{seg}_gyro"][i].astype(float),
                arrays[f"left_{seg}_accel"][i].astype(float),
            )
            for seg in spec.segments
        }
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
