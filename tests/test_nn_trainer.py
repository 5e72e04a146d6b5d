"""Trainer, checkpoints and the replay ring (nn_server/trainer.py, checkpoint.py, replay.py).

Frames are procedural (tests/nn_synth.py: a kite with coloured corner discs drawn at exact sub-pixel
positions), not rendered, so that these tests need no GL."""

import threading

import numpy as np
import pytest
import torch
from nn_synth import synth_frames

from nn_server import checkpoint as C
from nn_server.heatmaps import HeatmapSpec
from nn_server.replay import ReplayRing
from nn_server.trainer import InputConfig, TrainConfig, Trainer

torch.set_num_threads(1)

TINY = {"name": "hourglass", "num_keypoints": 4, "features": 32}


def _train(frames, steps, **tc):
    t = Trainer(
        TINY,
        InputConfig(64, 64),
        HeatmapSpec(4, 6.0),
        TrainConfig(**{"augment": False, "lr": 3e-3, "schedule": "cosine", "total_steps": steps, **tc}),
    )
    rng = np.random.default_rng(0)
    for _ in range(steps):
        t.train_on([frames[j] for j in rng.choice(len(frames), 8, replace=False)])
    return t


@pytest.fixture(scope="module")
def frames():
    return synth_frames(20, seed=0)


@pytest.fixture(scope="module")
def fp32_trained(frames):
    return _train(frames, 150, bf16="off")


def test_tiny_model_reaches_pck2_on_its_visible_training_keypoints(fp32_trained, frames):
    res = fp32_trained.evaluate(frames)
    assert res["n"] == 80
    assert res["pck@2px"] >= 0.95


def test_bf16_inference_of_fp32_model_within_half_pixel(fp32_trained, frames):
    errs = []
    for s in frames + synth_frames(10, seed=5):
        a = fp32_trained.predict_arrays(s.image, bf16=False)["uv"]
        b = fp32_trained.predict_arrays(s.image, bf16=True)["uv"]
        errs.append(np.linalg.norm(a - b, axis=1))
    e = np.concatenate(errs)
    assert (e <= 0.5).mean() >= 0.95


def test_checkpoint_round_trip_gives_identical_predictions(fp32_trained, frames, tmp_path):
    path = fp32_trained.save(tmp_path / "m.ckpt")
    assert not (tmp_path / "m.ckpt.tmp").exists()
    ck = C.load_checkpoint(path)
    assert ck["format"] == "keyloc.ckpt" and ck["step"] == 150
    assert ck["input"] == {"height": 64, "width": 64, "mode": "full", "crop_pad": 0.15, "normalize": False}
    assert ck["heatmap"] == {"stride": 4, "sigma_px": 6.0, "decoder": "dark"}
    assert ck["rng_state"]["torch"].dtype == torch.uint8
    t2 = Trainer.from_checkpoint(path)
    for s in frames[:5]:
        a = fp32_trained.predict_arrays(s.image)
        b = t2.predict_arrays(s.image)
        assert np.array_equal(a["uv"], b["uv"]) and np.array_equal(a["score"], b["score"])


def test_resumed_trainer_continues_with_the_same_losses(frames, tmp_path):
    t = _train(frames, 3, bf16="off", augment=True)
    t.save(tmp_path / "a.ckpt")
    batch_frames = frames[:8]
    ref = [t.train_on(batch_frames)["loss"] for _ in range(3)]
    t2 = Trainer.from_checkpoint(tmp_path / "a.ckpt")
    got = [t2.train_on(batch_frames)["loss"] for _ in range(3)]
    assert np.allclose(ref, got, rtol=0, atol=1e-6)


def test_corrupt_checkpoint_gives_a_clear_error(fp32_trained, tmp_path):
    good = fp32_trained.save(tmp_path / "good.ckpt").read_bytes()
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(good[: len(good) // 2])
    with pytest.raises(C.CheckpointError, match="corrupt or truncated"):
        C.load_checkpoint(bad)
    bad.write_bytes(b"not a checkpoint at all")
    with pytest.raises(C.CheckpointError, match="bad.ckpt"):
        C.load_checkpoint(bad)
    with pytest.raises(C.CheckpointError, match="no such"):
        C.load_checkpoint(tmp_path / "missing.ckpt")


def test_replay_ring_evicts_oldest_and_serves_fresh_frames_first():
    ring = ReplayRing(capacity=4, min_fill=2, fresh_max=1.0)
    assert not ring.ready()
    for i in range(6):
        ring.add(i)
    assert ring.ready()
    assert ring.items() == [2, 3, 4, 5] and ring.stats()["evicted"] == 2
    rng = np.random.default_rng(0)
    assert ring.sample(2, rng) == ([2, 3], 2)
    assert ring.sample(2, rng) == ([4, 5], 2)
    items, n_fresh = ring.sample(2, rng)
    assert n_fresh == 0 and set(items) <= {2, 3, 4, 5}
    assert ring.stats()["fresh_fraction_total"] == pytest.approx(4 / 6)


def test_replay_ring_caps_the_fresh_share_of_a_batch():
    ring = ReplayRing(capacity=8, min_fill=1, fresh_max=0.5)
    for i in range(8):
        ring.add(i)
    items, n_fresh = ring.sample(4, np.random.default_rng(0))
    assert n_fresh == 2 and items[:2] == [0, 1]


def test_replay_ring_is_thread_safe():
    ring = ReplayRing(capacity=1000, min_fill=1)

    def adder(base):
        for i in range(500):
            ring.add(base + i)

    threads = [threading.Thread(target=adder, args=(k * 1000,)) for k in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert ring.stats()["added"] == 2000 and len(ring) == 1000 and ring.stats()["evicted"] == 1000


@pytest.mark.parametrize(
    "cfg",
    [
        {"name": "hourglass", "features": 16, "prior_channels": True},
        {"name": "filtering", "features": 16},
        {"name": "resnet_reg"},
        {"name": "roked", "prior_channels": True, "logvar_head": True},
        {"name": "dream"},
    ],
    ids=lambda c: c["name"],
)
def test_every_network_trains_and_predicts(cfg, frames):
    t = Trainer(
        {**cfg, "num_keypoints": 4}, InputConfig(64, 64), train_cfg=TrainConfig(batch_size=2, bf16="off")
    )
    before = {k: v.clone() for k, v in t.model.state_dict().items()}
    r1 = t.train_on(frames[:2])
    r2 = t.train_on(frames[:2])
    assert np.isfinite(r1["loss"]) and np.isfinite(r2["loss"]) and r2["step"] == 2
    assert any(not torch.equal(before[k], v) for k, v in t.model.state_dict().items())
    s = frames[0]
    p = t.predict_arrays(s.image, prior_uv=s.uv if t.model.uses_priors else None)
    assert p["uv"].shape == (4, 2) and np.all(np.isfinite(p["uv"]))


def test_crop_mode_inference_box_comes_from_caller_or_prior_never_from_ground_truth():
    from nn_server.augment import apply_affine
    from nn_server.trainer import Sample

    t = Trainer(TINY, InputConfig(64, 64, mode="crop", crop_pad=0.1), train_cfg=TrainConfig(augment=False))
    img = np.zeros((240, 320, 3), np.uint8)
    uv = np.array([[100.0, 50.0], [140.0, 90.0], [120.0, 70.0], [110.0, 60.0]])
    a = t.prepare(Sample(img, uv, np.full(4, 3)), train=False).A
    b = t.prepare(Sample(img, uv + 50, np.full(4, 3)), train=False).A
    assert np.array_equal(a, b)  # GT keypoints do not move the inference crop
    # no box and no prior: the whole image (its long side fills the input)
    assert np.allclose(apply_affine(a, [[-0.5, 119.5], [319.5, 119.5]]), [[-0.5, 31.5], [63.5, 31.5]])
    # a prior: its box, padded by 10 % per side, centred
    prior = np.array([[100.0, 50.0], [140.0, 90.0], [100.0, 90.0], [140.0, 50.0]])
    p = t.prepare(Sample(img, uv, np.full(4, 3), prior_uv=prior), train=False)
    assert np.allclose(apply_affine(p.A, [[120.0, 70.0]]), [[31.5, 31.5]])
    assert np.allclose(apply_affine(p.A, [[96.0, 70.0], [144.0, 70.0]])[:, 0], [-0.5, 63.5])
    # the caller's box wins over the prior
    c = t.prepare(
        Sample(img, uv, np.full(4, 3), prior_uv=prior, box=np.array([0.0, 0.0, 60.0, 60.0])), train=False
    )
    assert np.allclose(apply_affine(c.A, [[30.0, 30.0]]), [[31.5, 31.5]])


def test_bf16_is_off_without_cpu_support_and_the_trainer_then_runs_fp32():
    from nn_server.trainer import bf16_supported

    assert bf16_supported(torch.device("cpu"), cpu_flags="fpu sse avx2 fma") is False
    t = Trainer(TINY, InputConfig(64, 64), train_cfg=TrainConfig(bf16="off", augment=False))
    assert not t.bf16 and not t.channels_last  # fp32 in NCHW, the faster fp32 layout here
    out = t.forward_eval(torch.rand(1, 3, 64, 64))
    assert out["heatmaps"][-1].dtype == torch.float32
