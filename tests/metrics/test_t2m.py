"""The official T2M evaluator loader: state dicts with the official key names and shapes,
saved as the benchmark's files are, load and give finite metrics; bad files are named."""
import math
import pickle

import numpy as np
import pytest
import torch

from diffkfc.metrics.evaluator import evaluator_metrics, load_evaluator
from diffkfc.metrics.t2m import MotionEncoder, MovementEncoder, TextEncoder, load_t2m_evaluator, t2m_files

# key names and shapes of the official t2m/text_mot_match/model/finest.tar
OFFICIAL = {
    "movement_encoder": {"main.0.weight": (512, 259, 4), "main.0.bias": (512,), "main.3.weight": (512, 512, 4),
                         "main.3.bias": (512,), "out_net.weight": (512, 512), "out_net.bias": (512,)},
    "text_encoder": {"pos_emb.weight": (300, 15), "input_emb.weight": (512, 300), "gru.weight_ih_l0": (1536, 512),
                     "gru.weight_hh_l0_reverse": (1536, 512), "output_net.0.weight": (512, 1024),
                     "output_net.1.weight": (512,), "output_net.3.weight": (512, 512), "hidden": (2, 1, 512)},
    "motion_encoder": {"input_emb.weight": (1024, 512), "gru.weight_ih_l0": (3072, 1024),
                       "output_net.0.weight": (1024, 2048), "output_net.1.bias": (1024,),
                       "output_net.3.weight": (512, 1024), "hidden": (2, 1, 1024)},
}
WORDS = ["unk", "a", "person", "walks", "forward", "jumps", "sos", "eos"]


def write_official(root, *, rename=None):
    torch.manual_seed(0)
    ckpt = {"movement_encoder": MovementEncoder(259).state_dict(), "text_encoder": TextEncoder().state_dict(),
            "motion_encoder": MotionEncoder().state_dict(), "epoch": 12, "total_it": 3000}
    if rename:
        part, old, new = rename
        ckpt[part][new] = ckpt[part].pop(old)
    files = t2m_files(root)
    for p in files.values():
        p.parent.mkdir(parents=True, exist_ok=True)
    torch.save(ckpt, files["checkpoint"])
    rng = np.random.default_rng(0)
    np.save(files["mean"], rng.normal(size=263).astype(np.float32))
    np.save(files["std"], rng.uniform(0.5, 1.5, 263).astype(np.float32))
    np.save(files["glove_vectors"], rng.normal(size=(len(WORDS), 300)).astype(np.float32))
    with open(files["glove_words"], "wb") as fh:
        pickle.dump(WORDS, fh)
    with open(files["glove_index"], "wb") as fh:
        pickle.dump({w: i for i, w in enumerate(WORDS)}, fh)
    return ckpt


def test_our_modules_have_the_official_keys_and_shapes():
    mods = {"movement_encoder": MovementEncoder(259), "text_encoder": TextEncoder(), "motion_encoder": MotionEncoder()}
    for part, keys in OFFICIAL.items():
        sd = mods[part].state_dict()
        for k, shape in keys.items():
            assert tuple(sd[k].shape) == shape, (part, k)


def test_loads_and_gives_finite_metrics(tmp_path):
    ckpt = write_official(tmp_path)
    ev = load_evaluator(f"t2m:{tmp_path}")
    torch.testing.assert_close(ev.motion.hidden.detach(), ckpt["motion_encoder"]["hidden"])
    rng = np.random.default_rng(1)
    n = 40
    texts = ["a person walks forward", "a/DET person/NOUN jumps/VERB"] * (n // 2)
    feats = rng.normal(size=(n, 64, 263)).astype(np.float32)
    lengths = rng.integers(40, 65, n)
    t = ev.encode_text(texts)
    m = ev.encode_motion(feats, lengths)
    assert t.shape == (n, 512) and m.shape == (n, 512)
    # frames past the receptive field of the last step used (length // 4 steps of two
    # stride-2 convolutions reach 2 frames past the length) do not change the embedding
    feats2 = feats.copy()
    feats2[0, lengths[0] + 3:] = 0
    torch.testing.assert_close(ev.encode_motion(feats2[:1], lengths[:1]), m[:1], atol=1e-4, rtol=1e-4)
    out = evaluator_metrics(t, m, ev.encode_motion(feats[::-1].copy(), lengths[::-1].copy()))
    assert set(out) >= {"fid", "rp1", "rp3", "mm_dist", "diversity"}
    assert all(math.isfinite(v) for v in out.values()), out


def test_renamed_key_is_named(tmp_path):
    write_official(tmp_path, rename=("text_encoder", "pos_emb.weight", "pos_embedding.weight"))
    with pytest.raises(ValueError, match=r"finest\.tar: 'text_encoder' .*missing key\(s\) \['pos_emb\.weight'\], "
                                         r"unexpected key\(s\) \['pos_embedding\.weight'\]"):
        load_t2m_evaluator(tmp_path)


def test_missing_files_are_listed(tmp_path):
    write_official(tmp_path)
    files = t2m_files(tmp_path)
    files["std"].unlink()
    files["glove_index"].unlink()
    with pytest.raises(FileNotFoundError, match=r"missing file\(s\):\n  std: .*std\.npy\n  glove_index: .*idx\.pkl"):
        load_evaluator(f"t2m:{tmp_path}")


def test_vocabulary_pickles_with_classes_are_refused(tmp_path):
    write_official(tmp_path)

    class Evil:
        def __reduce__(self):
            return (print, ("ran",))

    with open(t2m_files(tmp_path)["glove_words"], "wb") as fh:
        pickle.dump([Evil()], fh)
    with pytest.raises(ValueError, match=r"our_vab_words\.pkl: not a plain-data pickle"):
        load_t2m_evaluator(tmp_path)
