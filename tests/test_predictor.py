"""TMSPPredictor with the real frozen encoders and a small untrained model."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tmsp.checkpoint import save_checkpoint
from tmsp.config import ModelConfig
from tmsp.model import TMSPModel
from tmsp.predictor import TMSPPredictor


class CountingImageEncoder:
    def __init__(self, inner):
        self.inner, self.images_seen = inner, 0

    def __call__(self, images):
        self.images_seen += len(images)
        return self.inner(images)


@pytest.fixture(scope="module")
def predictor(tmp_path_factory):
    from tmsp.encoders import ImageEncoder

    torch.manual_seed(0)
    folder = save_checkpoint(tmp_path_factory.mktemp("ck"), TMSPModel(ModelConfig()), dict(threshold=0.6))
    return TMSPPredictor.from_pretrained(folder, image_encoder=CountingImageEncoder(ImageEncoder()))


def inputs(b=4, t=30, seed=0):
    rng = np.random.default_rng(seed)
    frame = rng.integers(0, 256, size=(128, 128, 3), dtype=np.uint8)
    images = np.stack([frame] * b)
    trajs = [rng.normal(size=(t + 5 * i, 8)).astype(np.float32) for i in range(b)]
    return images, ["pick up the red cube"] * b, trajs


def test_probabilities_shape_range_and_threshold(predictor):
    p = predictor.predict_proba(*inputs())
    assert p.shape == (4,) and np.all((p >= 0) & (p <= 1))
    assert predictor.threshold == 0.6


def test_batched_equals_one_by_one_and_any_length(predictor):
    images, texts, trajs = inputs(b=3)
    batched = predictor.predict_proba(images, texts, trajs)
    single = [predictor.predict_proba(images[i : i + 1], texts[i : i + 1], trajs[i : i + 1])[0] for i in range(3)]
    np.testing.assert_allclose(batched, single, atol=1e-5)
    assert predictor.predict_proba(images[:1], texts[:1], [np.zeros((1, 8), np.float32)]).shape == (1,)


def test_a_repeated_frame_is_encoded_once(predictor):
    images, texts, trajs = inputs(b=6, seed=3)
    before = predictor.image_encoder.images_seen
    predictor.predict_proba(images, texts, trajs)
    predictor.predict_proba(images[:2], texts[:2], trajs[:2])
    assert predictor.image_encoder.images_seen - before == 1


def test_the_trajectory_changes_the_prediction(predictor):
    images, texts, trajs = inputs(b=2, seed=4)
    p1 = predictor.predict_proba(images, texts, trajs)
    p2 = predictor.predict_proba(images, texts, [t + 0.5 for t in trajs])
    assert not np.allclose(p1, p2)


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda i, t, r: (i.astype(np.float32), t, r), "uint8"),
        (lambda i, t, r: (i[:, :64], t, r), r"\(B, 128, 128, 3\)"),
        (lambda i, t, r: (i, t[:-1], r), "list of 4 strings"),
        (lambda i, t, r: (i, ["", *t[1:]], r), "instruction 0 must be a non-empty string, got ''$"),
        (lambda i, t, r: (i, [*t[:3], " \n\t"], r), r"instruction 3 must be a non-empty string, got ' \\n\\t'$"),
        (lambda i, t, r: (i, [42, *t[1:]], r), "instruction 0 must be a non-empty string, got 42"),
        (lambda i, t, r: (i, "pick", r), "list of 4 strings"),
        (lambda i, t, r: (i, t, [x[:, :7] for x in r]), r"\(T >= 1, 8\)"),
        (lambda i, t, r: (i, t, [np.full((5, 8), np.nan)] * 4), "NaN"),
        (lambda i, t, r: (i, t, r[:2]), "expected 4 trajectories"),
        (lambda i, t, r: (i, t, r, None, i[:2]),
         r"start_images must match images \(4, 128, 128, 3\), got \(2, 128, 128, 3\)"),
    ],
)
def test_bad_input_is_a_clear_error(predictor, change, message):
    with pytest.raises(ValueError, match=message):
        predictor.predict_proba(*change(*inputs()))


def test_a_long_instruction_is_truncated_to_the_encoder_window_with_a_warning(predictor, recwarn):
    images, _, trajs = inputs(b=1, seed=5)
    predictor.predict_proba(images, ["put the green cylinder on the plate"], trajs)
    assert not [w for w in recwarn if "truncated" in str(w.message)]  # a short one: no warning
    long = "pick up the red cube that is next to the blue one and " * 5
    with pytest.warns(UserWarning, match=r"instruction truncated to its first 32 tokens \(it has 6\d; the rest is not read\)"):
        p1 = predictor.predict_proba(images, [long], trajs)
    with pytest.warns(UserWarning, match="truncated"):
        p2 = predictor.predict_proba(images, [long + "then lift it high"], trajs)
    np.testing.assert_array_equal(p1, p2)  # the words past the window are not read
    assert np.isfinite(p1).all()


def test_unknown_words_are_still_scored(predictor):
    tokenizer = predictor.text_encoder.tokenizer
    texts = ["pick up the \N{UNICORN FACE} florbix", "grab the zorblaxian qwfpgj"]
    assert tokenizer.tokenize("\N{UNICORN FACE}") == [tokenizer.unk_token]  # the emoji is [UNK]
    pieces = tokenizer.tokenize("florbix")
    assert len(pieces) > 1 and tokenizer.unk_token not in pieces  # an unknown word is split into word pieces
    images, _, trajs = inputs(b=2, seed=6)
    p = predictor.predict_proba(images, texts, trajs)
    assert p.shape == (2,) and np.isfinite(p).all() and np.all((p > 0) & (p < 1))
    # the pieces are read, not dropped: without the unknown words the same inputs score otherwise
    assert np.all(predictor.predict_proba(images, ["pick up the", "grab the"], trajs) != p)


def test_the_shipped_checkpoint_loads_and_scores():
    from tmsp.predictor import DEFAULT_CHECKPOINT, ENSEMBLE_FILE

    predictor = TMSPPredictor.from_pretrained()
    assert (DEFAULT_CHECKPOINT / ENSEMBLE_FILE).is_file() and len(predictor.members) == 4
    # The operating point chosen by risk control on benchmark blocks 40-43 of the TMSP tasks and 40-41
    # of the stock tasks (docs/RESULTS.md); the blocks earlier checkpoints were designed or reported on
    # are recorded as analysed.
    source = predictor.metadata["threshold_source"]
    assert predictor.threshold == 0.23 and predictor.raise_per_failure == 0.0
    assert source["dev_blocks"] == [0, 1, 2, 3, 40, 41, 42, 43, 50, 51, 52, 53, 60, 61, 62, 63, 90, 91, 92, 93, 94, 95,
                                    100, 101]
    assert "PickCube-v1" in source["tasks"] and "TMSPPlace-v1" in source["tasks"]
    assert predictor.head is not None  # the grounding head (tmsp.head), with its locator
    starts = []
    for member in predictor.metadata["members"]:
        single = TMSPPredictor.from_pretrained(DEFAULT_CHECKPOINT / member)
        assert single.metadata["variant"] == "traj_in_image"
        starts.append(single.metadata.get("init_from"))
    # each member is the TMSP-only predictor's member (git rev:path) fine-tuned on the stock tasks
    assert starts == [f"9e3d539:tmsp/checkpoints/tmsp-default/members/{i}" for i in range(4)]
    p = predictor.predict_proba(*inputs(b=2))
    assert p.shape == (2,) and np.isfinite(p).all()
    # words outside the training vocabulary are read as their concepts (tmsp.vocabulary)
    images, _, trajs = inputs(b=1)
    read = predictor.predict_proba(images, ["hoist the cobalt canister"], trajs)
    assert read == predictor.predict_proba(images, ["pick up the blue cylinder"], trajs)
    predictor.vocabulary = None
    assert predictor.predict_proba(images, ["hoist the cobalt canister"], trajs) != read


def test_the_text_encoders_word_vectors_are_unit_and_do_not_depend_on_the_batch():
    from tmsp import encoders

    enc = encoders.TextEncoder()
    both = enc.embed_words(["crimson", "a sea-green tin can"])
    alone = enc.embed_words(["a sea-green tin can"])
    assert both.shape == (2, 384) and both.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(both, axis=1), 1.0, rtol=0, atol=1e-5)
    np.testing.assert_allclose(alone[0], both[1], rtol=0, atol=1e-5)
    red, blue = enc.embed_words(["red", "blue"])
    assert both[0] @ red > both[0] @ blue  # the pretrained encoder knows what crimson is


def test_the_instruction_cache_is_bounded_and_changes_no_value(monkeypatch):
    from tmsp import encoders

    monkeypatch.setattr(encoders, "TEXT_CACHE_SIZE", 3)
    enc = encoders.TextEncoder()
    texts = [f"pick up the cube number {i}" for i in range(5)]
    first, mask = enc.encode(texts)  # 5 new strings in one call: all returned, then the oldest 2 evicted
    assert list(enc._cache) == texts[2:]
    again, mask_again = enc.encode([texts[0]])  # evicted: encoded again, alone, to the same value
    # to float32 rounding: alone or in a batch of 5, the kernels sum in another order (~2e-6 on 2 threads)
    torch.testing.assert_close(again[0], first[0], rtol=0, atol=1e-5)
    assert torch.equal(mask_again[0], mask[0]) and list(enc._cache) == texts[3:] + texts[:1]


@pytest.mark.parametrize("bad", [-1.0, "high", float("nan"), True])
def test_a_checkpoint_raise_per_failure_that_is_not_a_number_at_least_zero_is_refused(bad):
    model = TMSPModel(ModelConfig())
    with pytest.raises(ValueError, match=r"'raise_per_failure' must be a finite number >= 0 \(logit units\), got"):
        TMSPPredictor(model, dict(threshold=0.5, raise_per_failure=bad), image_encoder=object(), text_encoder=object())
    ok = TMSPPredictor(model, dict(threshold=0.5, raise_per_failure=1), image_encoder=object(), text_encoder=object())
    assert ok.raise_per_failure == 1.0


def test_runs_on_the_device_it_is_given_and_refuses_an_unknown_one(tmp_path):
    default, on_cpu = TMSPPredictor.from_pretrained(), TMSPPredictor.from_pretrained(device="cpu")  # with its head
    assert default.device == on_cpu.device == torch.device("cpu")
    assert {p.device.type for p in on_cpu.model.parameters()} == {"cpu"}
    images, texts, trajs = inputs()
    cameras = default._training_cameras(len(images))
    np.testing.assert_array_equal(on_cpu.predict_proba(images, texts, trajs, cameras=cameras, start_images=images),
                                  default.predict_proba(images, texts, trajs, cameras=cameras, start_images=images))
    folder = save_checkpoint(tmp_path, TMSPModel(ModelConfig()), dict(threshold=0.6))
    for bad in ("gpu0", "banana:3") + (() if torch.cuda.is_available() else ("cuda",)):  # not on this machine
        with pytest.raises(ValueError, match=f"device must be a torch device this machine has .*, got '{bad}'"):
            TMSPPredictor.from_pretrained(folder, device=bad)


def test_a_batch_of_more_distinct_frames_than_the_cache_keeps_is_scored(predictor):
    from tmsp.predictor import IMAGE_CACHE_SIZE

    b = IMAGE_CACHE_SIZE + 8
    rng = np.random.default_rng(11)
    images = rng.integers(0, 256, size=(b, 128, 128, 3), dtype=np.uint8)  # every frame distinct
    trajs = [rng.normal(size=(20, 8)).astype(np.float32) for _ in range(b)]
    p = predictor.predict_proba(images, ["pick up the red cube"] * b, trajs)
    assert p.shape == (b,) and np.isfinite(p).all()
    # each frame is scored as it is alone (a cache trimmed before stacking lost the batch's first frames)
    np.testing.assert_allclose(p[:2], predictor.predict_proba(images[:2], ["pick up the red cube"] * 2, trajs[:2]),
                               rtol=0, atol=1e-6)


def test_words_the_vocabulary_cannot_read_are_warned_once_per_instruction(predictor, caplog):
    from tmsp.vocabulary import Canonicalizer

    own, predictor.vocabulary = predictor.vocabulary, Canonicalizer(["pick", "up", "the", "red", "cube"])
    try:
        images, _, trajs = inputs(b=3)
        texts = ["pick up the zorblat cube", "pick up the zorblat cube", "pick up the red cube"]
        with caplog.at_level("WARNING", logger="tmsp.predictor"):
            predictor.predict_proba(images, texts, trajs)
            predictor.predict_proba(images[:1], texts[:1], trajs[:1])
    finally:
        predictor.vocabulary = own
    assert [r.getMessage() for r in caplog.records] == [
        "instruction 'pick up the zorblat cube': the predictor cannot read 'zorblat' and scores it as 'pick up the cube'"]
