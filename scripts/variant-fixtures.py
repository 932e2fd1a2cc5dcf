#!/usr/bin/env python3
"""Builds tests/fixtures/variant: Moto models at sizes unlike the official fixtures' (odd head
dims, widths that are not multiples of 4, another image and patch size, 5 queries, 100 codes,
3 steps, chunk 4, 5-dim actions, a T5 whose heads x d_kv differs from d_model), stored in the
official file formats, with the expected outputs of a PyTorch reference.

The reference runs transformers' own ViTMAEModel, T5EncoderModel, ViTEncoder and GPT-2 blocks;
Moto's glue (M-Former embeddings, VQ, decoder head, Moto-GPT token layout, masks, heads, greedy
decoding) follows ../shared/moto-architecture.md. Before it writes anything, it reproduces the
official fixtures (tests/fixtures/expected) from tests/fixtures/official, so the glue is checked
against the official code's outputs.

Needs torch 2.4 and transformers 4.38.2 (not needed by the tests):
    python3 scripts/variant-fixtures.py            # from the repository root
`--sizes released --out DIR` writes the same set at the released sizes (about 2.5 GB); then
`MOTO_VARIANT=DIR cargo test --release --test variant` runs the same checks on it.
"""
import copy
import json
import os
import re
import shutil
import sys

import numpy as np
import torch
import torch.nn.functional as F
import transformers
from PIL import Image
from safetensors.torch import load_file, save_file

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FIX = os.path.join(ROOT, "tests/fixtures")
OUT = os.path.join(FIX, "variant")
CLIP = "calvin_2786_2850"
SAMPLES = os.path.join(ROOT, "weights/samples")
# Frames of three sample clips (RT-1 320 x 256, CALVIN 200 x 200): pairs across clips make the
# random tokenizer's ids differ from pair to pair.
VARIANT_FRAMES = ["fractal20220817_eps_00084175/000", "fractal20220817_eps_00084175/030", "fractal20220817_eps_00083076/015",
                  "task_ABC_D_validation_eps_13126_13190/000", "task_ABC_D_validation_eps_13126_13190/060"]
VARIANT_INSTRUCTION = json.load(open(os.path.join(ROOT, "weights/samples/instructions.json")))["fractal20220817_eps_00084175"]
torch.set_num_threads(1)
torch.use_deterministic_algorithms(True)


# ---------------------------------------------------------------- preprocessing (P1, §2)
def preprocess(path, size, mean, std):
    img = torch.from_numpy(np.asarray(Image.open(path).convert("RGB"))).permute(2, 0, 1).float() / 255
    img = F.interpolate(img[None], size=(size, size), mode="bicubic", antialias=True, align_corners=False)[0]
    m, s = torch.tensor(mean)[:, None, None], torch.tensor(std)[:, None, None]
    return (img - m) / s


# ---------------------------------------------------------------- frozen encoders (transformers)
def mae_forward(mae, pixels):
    """ViTMAEModel with mask ratio 0 and the identity patch order (noise = arange)."""
    b = pixels.shape[0]
    p = (mae.config.image_size // mae.config.patch_size) ** 2
    noise = torch.arange(p, dtype=torch.float32)[None].expand(b, p)
    return mae(pixel_values=pixels, noise=noise).last_hidden_state


def load_mae(folder):
    cfg = transformers.ViTMAEConfig.from_pretrained(folder)
    cfg.mask_ratio = 0.0
    return transformers.ViTMAEModel.from_pretrained(folder, config=cfg).eval()


def vit_encoder(sd, prefix, cfg):
    c = transformers.ViTConfig(hidden_size=cfg["hidden_size"], num_hidden_layers=cfg["num_hidden_layers"], num_attention_heads=cfg["num_attention_heads"],
                               intermediate_size=cfg["intermediate_size"], hidden_act=cfg["hidden_act"], layer_norm_eps=float(cfg["layer_norm_eps"]),
                               qkv_bias=cfg["qkv_bias"], hidden_dropout_prob=0.0, attention_probs_dropout_prob=0.0)
    enc = transformers.models.vit.modeling_vit.ViTEncoder(c).eval()
    enc.load_state_dict({k[len(prefix):]: v for k, v in sd.items() if k.startswith(prefix)})
    return enc


# ---------------------------------------------------------------- latent motion tokenizer (§4)
def linear(sd, name, x):
    return F.linear(x, sd[name + ".weight"], sd.get(name + ".bias"))


def resampler(sd, name, x):
    return linear(sd, name + ".2", torch.tanh(linear(sd, name + ".0", x)))


class Tokenizer:
    def __init__(self, folder, mae_folder):
        import yaml
        self.cfg = yaml.safe_load(open(os.path.join(folder, "config.yaml")))
        self.sd = torch.load(os.path.join(folder, "pytorch_model.bin"), map_location="cpu", weights_only=True)
        self.mae = load_mae(mae_folder)
        mf, dec = self.cfg["m_former"]["config"], self.cfg["decoder"]["config"]
        self.mf_cfg, self.dec_cfg = mf, dec
        self.mf_enc = vit_encoder(self.sd, "m_former.encoder.", mf)
        self.dec_enc = vit_encoder(self.sd, "decoder.transformer.encoder.", dec)

    def ln(self, name, x, eps):
        return F.layer_norm(x, x.shape[-1:], self.sd[name + ".weight"], self.sd[name + ".bias"], eps)

    def tokenize(self, frames):
        """frames (F, 3, S, S): MAE features, M-Former output and queries, vq_down, ids of the F-1 pairs."""
        sd, q = self.sd, self.mf_cfg["query_num"]
        with torch.no_grad():
            feats = mae_forward(self.mae, frames)
            c, g = feats[:-1], feats[1:]
            b = c.shape[0]
            proj = lambda x: linear(sd, "m_former.embeddings.projection", x)
            s = torch.cat([sd["m_former.embeddings.latent_motion_token"].expand(b, -1, -1), proj(c), sd["m_former.embeddings.sep_token"].expand(b, -1, -1), proj(g)], 1)
            s = s + sd["m_former.embeddings.position_embeddings"] + sd["m_former.embeddings.token_type_embeddings"][0]
            out = self.ln("m_former.layernorm", self.mf_enc(s).last_hidden_state, float(self.mf_cfg["layer_norm_eps"]))
            z = resampler(sd, "vq_down_resampler", out[:, :q])
            ids = vq_ids(z.reshape(-1, z.shape[-1]), sd["vector_quantizer.embedding.weight"]).reshape(b, q)
        return dict(mae=feats, mformer=out, queries=out[:, :q], vq_down=z, ids=ids)

    def decode(self, cond, ids):
        sd, dc = self.sd, self.dec_cfg
        with torch.no_grad():
            u = resampler(sd, "vq_up_resampler", sd["vector_quantizer.embedding.weight"][ids])  # (B, Q, D)
            b, d = u.shape[0], u.shape[-1]
            pe = "decoder.transformer.embeddings."
            x = F.conv2d(cond, sd[pe + "patch_embeddings.projection.weight"], sd[pe + "patch_embeddings.projection.bias"], stride=dc["patch_size"])
            x = x.flatten(2).transpose(1, 2)
            x = x + linear(sd, pe + "query_pooling_layer", u.reshape(b, 1, -1)) + sd[pe + "position_embeddings"]
            x = self.ln("decoder.transformer.layernorm", self.dec_enc(x).last_hidden_state, float(dc["layer_norm_eps"]))
            gsz = int(round(x.shape[1] ** 0.5))
            x = x.transpose(1, 2).reshape(b, d, gsz, gsz)
            x = F.conv2d(x, sd["decoder.decoder.0.weight"], sd["decoder.decoder.0.bias"])
            return F.pixel_shuffle(x, dc["encoder_stride"])


def vq_ids(z, e):
    d = (z ** 2).sum(1, keepdim=True) + (e ** 2).sum(1) - 2 * z @ e.t()
    return torch.argmin(d, 1)


# ---------------------------------------------------------------- Moto-GPT (§5)
class MotoGpt:
    def __init__(self, folder, mae_folder, t5_folder):
        import yaml
        self.cfg = yaml.safe_load(open(os.path.join(folder, "config.yaml")))
        self.sd = torch.load(os.path.join(folder, "pytorch_model.bin"), map_location="cpu", weights_only=True)
        self.mae = load_mae(mae_folder)
        self.t5 = transformers.T5EncoderModel.from_pretrained(t5_folder).eval()
        self.text = transformers.AutoTokenizer.from_pretrained(t5_folder)
        gc = self.cfg["model_causal_transformer"]["config"]
        conf = transformers.GPT2Config(vocab_size=gc["vocab_size"], n_embd=gc["n_embd"], n_layer=gc["n_layer"], n_head=gc["n_head"],
                                       activation_function=gc["activation_function"], n_positions=gc["n_positions"], resid_pdrop=0, embd_pdrop=0, attn_pdrop=0)
        self.gpt = transformers.GPT2Model(conf).eval()
        pre = "model_causal_transformer."
        missing, unexpected = self.gpt.load_state_dict({k[len(pre):]: v for k, v in self.sd.items() if k.startswith(pre)}, strict=False)
        assert all(k == "wpe.weight" or k.endswith("attn.bias") or k.endswith("masked_bias") for k in missing + unexpected), (missing, unexpected)
        c = self.cfg
        self.t, self.chunk, self.per = c["sequence_length"], c["chunk_size"], c["per_latent_motion_len"]
        self.act_pred, self.lat_pred = c["act_pred"], c["latent_motion_pred"]
        self.ntok = (1 + self.per if self.lat_pred else 0) + (self.chunk if self.act_pred else 0)

    def gpt_forward(self, x, mask):
        """trajectory_gpt2: no position embeddings, the 4-D mask added as (1 - M) * -1e4 (§5.6)."""
        add = (1.0 - mask.float()) * -10000.0
        for blk in self.gpt.h:
            x = blk(x, attention_mask=add)[0]
        return self.gpt.ln_f(x)

    def prepare(self, frame, instruction, mlmp):
        sd, h = self.sd, self.cfg["hidden_size"]
        with torch.no_grad():
            tok = self.text([instruction], return_tensors="pt")
            lang = self.t5(input_ids=tok.input_ids, attention_mask=tok.attention_mask).last_hidden_state
            feats = mae_forward(self.mae, frame[None])
            cond_vec = sd["embed_condition.weight"].view(1, 1, h)
            cond = torch.cat([linear(sd, "embed_lang", lang) + cond_vec, linear(sd, "embed_patch", feats[:, 1:]) + cond_vec, linear(sd, "embed_img", feats[:, :1]) + cond_vec], 1)
        return dict(ids=tok.input_ids, lang=lang, cond=cond, mlmp=mlmp)

    def stacked_and_mask(self, p, ids):
        sd, h, t, per, chunk, ntok = self.sd, self.cfg["hidden_size"], self.t, self.per, self.chunk, self.ntok
        cond = p["cond"]
        ncond = cond.shape[1]
        steps = []
        for s in range(t):
            parts = []
            if self.lat_pred:
                parts += [sd["latent_motion_queries.weight"], sd["embed_latent_motion.weight"][ids[s]]]
            if self.act_pred:
                parts += [sd["action_chunk_queries.weight"][s * chunk:(s + 1) * chunk] + sd["action_queries.weight"]]
            steps.append(torch.cat(parts, 0))
        x = torch.cat([cond, torch.cat(steps, 0)[None]], 1)
        x = F.layer_norm(x, (h,), sd["embed_ln.weight"], sd["embed_ln.bias"], 1e-5)
        n = ncond + t * ntok
        key = torch.ones(n, dtype=torch.long)
        for s in range(t):
            if self.act_pred:
                key[ncond + s * ntok + ntok - chunk: ncond + (s + 1) * ntok] = 0
        m = key[None].expand(n, n).clone()
        if self.lat_pred and self.act_pred:
            keep = 1 if p["mlmp"] == 0 else 0
            m[:ncond, ncond:] = 0
            for s in range(t):
                rows = slice(ncond + s * ntok + 1 + per, ncond + (s + 1) * ntok)
                for s2 in range(t):
                    m[rows, ncond + s2 * ntok: ncond + s2 * ntok + 1 + per] = keep
        return x, m

    def forward(self, p, ids):
        sd, h, t, per, chunk, ntok = self.sd, self.cfg["hidden_size"], self.t, self.per, self.chunk, self.ntok
        with torch.no_grad():
            x, m = self.stacked_and_mask(p, ids)
            hid = self.gpt_forward(x, m[None, None])
            act = hid[0, x.shape[1] - t * ntok:].reshape(t, ntok, h)
            out = dict(stacked=x[0], mask=m, hidden=hid[0])
            if self.lat_pred:
                out["logits"] = F.linear(act[:, :per], sd["pred_latent_motion_head.weight"])
            if self.act_pred:
                e = act[:, ntok - chunk:]
                e = linear(sd, "pred_act_mlps.1", linear(sd, "pred_act_mlps.0", e))
                out["arm"], out["gripper"] = linear(sd, "pred_arm_act", e), linear(sd, "pred_gripper_act", e)
        return out

    def greedy_step(self, p, ids, s):
        """Greedy decoding of step s (buffer_len s+1): ids and the logits of each slot (§5.8)."""
        ids = ids.clone()
        logits = []
        for j in range(self.per):
            lg = self.forward(p, ids)["logits"][s, j]
            logits.append(lg)
            ids[s, j] = torch.argmax(torch.softmax(lg, -1))
        return ids, torch.stack(logits)


    def beam_step(self, p, ids, s, k):
        """Deterministic beam search of step s with k beams (§5.8, §0b.9): the best beam's ids."""
        lp = torch.log(torch.softmax(self.forward(p, ids)["logits"][s, 0], -1))
        score, idx = torch.topk(lp, k)
        beams = [ids.clone() for _ in range(k)]
        for b in range(k):
            beams[b][s, 0] = idx[b]
        for j in range(1, self.per):
            lps = torch.stack([torch.log(torch.softmax(self.forward(p, x)["logits"][s, j], -1)) for x in beams])
            v = lps.shape[1]
            score, idx = torch.topk((score[:, None] + lps).flatten(), k)
            beams = [beams[i // v].clone() for i in idx.tolist()]
            for b in range(k):
                beams[b][s, j] = idx[b] % v
        return beams[int(torch.argmax(score))]

    def loglik(self, p, ids):
        """Log-likelihood of each id under the teacher-forced pass (t, per)."""
        lp = torch.log_softmax(self.forward(p, ids)["logits"], -1)
        return lp.gather(-1, ids[..., None])[..., 0]


# ---------------------------------------------------------------- self-check on the official fixtures
def close(what, got, want, tol=1e-5):
    got, want = got.detach().double(), want.detach().double()
    err = ((got - want).abs().max() / want.abs().max().clamp_min(1e-30)).item()
    print(f"  {what}: max rel err {err:.2e}")
    assert err <= tol, what


def check_against_official():
    o, ex = os.path.join(FIX, "official"), os.path.join(FIX, "expected")
    print("reference vs the official fixtures:")
    tk = Tokenizer(os.path.join(o, "latent_motion_tokenizer"), os.path.join(o, "vit-mae"))
    want = load_file(os.path.join(ex, "tokenizer.safetensors"))
    pp = json.load(open(os.path.join(o, "vit-mae/preprocessor_config.json")))
    fr = torch.stack([preprocess(os.path.join(FIX, f"inputs/{CLIP}_{f}.png"), pp["size"], pp["image_mean"], pp["image_std"]) for f in ["f000", "f005", "f010", "f015", "f020"]])
    r = tk.tokenize(fr)
    close("MAE", r["mae"], want[f"{CLIP}.mae_last_hidden_state"])
    close("M-Former", r["mformer"], want[f"{CLIP}.pairs.mformer_last_hidden_state"])
    close("vq_down", r["vq_down"], want[f"{CLIP}.pairs.vq_down"])
    assert torch.equal(r["ids"], want[f"{CLIP}.pairs.indices"])
    close("decode", tk.decode(fr[:4], r["ids"]), want[f"{CLIP}.decode.recons"])
    t5 = load_file(os.path.join(ex, "t5.safetensors"))
    for name in ["moto_gpt_pretrained", "moto_gpt_finetuned_rt1"]:
        g = MotoGpt(os.path.join(o, name), os.path.join(o, "vit-mae"), os.path.join(o, "t5"))
        w = load_file(os.path.join(ex, name + ".safetensors"))
        p = g.prepare(fr[0], "pick up the red block", 1)
        if name == "moto_gpt_pretrained":
            close("T5", p["lang"], t5["single.0.last_hidden_state"])
            out = g.forward(p, w["inputs.latent_motion_ids"][0])
            close("stacked", out["stacked"], w["tf.stacked_inputs"][0])
            assert torch.equal(out["mask"], w["tf.stacked_attention_mask"][0, 0].long())
            close("hidden", out["hidden"], w["tf.gpt_last_hidden_state"][0])
            close("logits", out["logits"], w["tf.latent_motion_logits"][0])
            ids = torch.zeros(g.t, g.per, dtype=torch.long)
            for s in range(2):
                ids, lg = g.greedy_step(p, ids, s)
                assert torch.equal(ids[s], w[f"greedy.buffer_len{s + 1}.latent_motion_id_preds"][0])
                close(f"greedy logits {s}", lg, w[f"greedy.buffer_len{s + 1}.step_logits"][0])
            ids = torch.zeros(g.t, g.per, dtype=torch.long)
            for s in range(2):
                ids = g.beam_step(p, ids, s, 3)
                assert torch.equal(ids[s], w[f"beam3.buffer_len{s + 1}.latent_motion_id_preds"][0])
            close("log-likelihood", g.loglik(p, w["inputs.latent_motion_ids"][0]), w["tf.loglik_per_token"][0])
        else:
            out = g.forward(p, torch.zeros(g.t, g.per, dtype=torch.long))
            assert torch.equal(out["mask"], w["mlmp1.stacked_attention_mask"][0, 0].long())
            close("hidden MLMP 1", out["hidden"], w["mlmp1.gpt_last_hidden_state"][0])
            close("arm MLMP 1", out["arm"], w["mlmp1.arm_action_preds"][0])
            close("gripper MLMP 1", out["gripper"], w["mlmp1.gripper_action_preds"][0])
            p0 = g.prepare(fr[0], "pick up the red block", 0)
            assert torch.equal(g.forward(p0, torch.zeros(g.t, g.per, dtype=torch.long))["mask"], w["mlmp0.stacked_attention_mask"][0, 0].long())
            ids = torch.zeros(g.t, g.per, dtype=torch.long)
            for s in range(2):
                ids, lg = g.greedy_step(p0, ids, s)
                assert torch.equal(ids[s], w[f"mlmp0.buffer_len{s + 1}.latent_motion_id_preds"][0])
            out = g.forward(p0, ids)
            close("arm MLMP 0", out["arm"], w["mlmp0.arm_action_preds"][0])


# ---------------------------------------------------------------- the variant models
SIZES = {
    # The committed set: sizes unlike the official fixtures'.
    "variant": dict(
        MAE=dict(hidden_size=44, num_hidden_layers=3, num_attention_heads=4, intermediate_size=90, image_size=48, patch_size=8),
        T5=dict(d_model=52, d_kv=10, num_heads=3, d_ff=70, num_layers=3, relative_attention_num_buckets=16, relative_attention_max_distance=40),
        TOK=dict(query_num=5, mf_hidden=36, mf_layers=3, mf_heads=3, mf_inter=70, codes=100, code_dim=20, dec_hidden=40, dec_layers=2, dec_heads=5, dec_inter=72),
        GPT=dict(n_embd=60, n_layer=2, n_head=5, act_dim=5, t=3, chunk=4, per=5, codes=100, n_positions=128)),
    # The released sizes (facebook/vit-mae-large, t5-base but for the fixture tokenizer's 232-piece
    # vocabulary, the released tokenizer and CALVIN Moto-GPT): about 2.5 GB, not committed.
    "released": dict(
        MAE=dict(hidden_size=1024, num_hidden_layers=24, num_attention_heads=16, intermediate_size=4096, image_size=224, patch_size=16),
        T5=dict(d_model=768, d_kv=64, num_heads=12, d_ff=3072, num_layers=12, relative_attention_num_buckets=32, relative_attention_max_distance=128),
        TOK=dict(query_num=8, mf_hidden=768, mf_layers=4, mf_heads=12, mf_inter=3072, codes=128, code_dim=32, dec_hidden=768, dec_layers=12, dec_heads=12, dec_inter=3072),
        GPT=dict(n_embd=768, n_layer=12, n_head=12, act_dim=7, t=2, chunk=5, per=8, codes=128, n_positions=1024)),
}
MAE, T5, TOK, GPT = (SIZES["variant"][k] for k in ("MAE", "T5", "TOK", "GPT"))


def randn(gen, shape, std):
    return torch.randn(shape, generator=gen) * std


def fill_random(module, seed):
    """Weights as the official fixtures draw them: gains 1 + 0.1 N, biases 0.05 N, matrices N(0, 1/fan_in)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, t in module.named_parameters():
            if "position_embeddings" in name:
                continue  # ViT-MAE's fixed sin-cos table
            if t.dim() == 1 and ("norm" in name or "ln" in name or name.endswith("layer_norm.weight")) and name.endswith("weight"):
                t.copy_(1 + randn(gen, t.shape, 0.1))
            elif t.dim() == 1:
                t.copy_(randn(gen, t.shape, 0.05))
            elif "embed" in name or "shared" in name or "relative_attention_bias" in name:
                t.copy_(randn(gen, t.shape, 1.0))
            else:
                fan_in = t.shape[0] if "c_attn" in name or "c_fc" in name or "c_proj" in name else t[0].numel()
                t.copy_(randn(gen, t.shape, fan_in ** -0.5))
                if name.endswith("SelfAttention.q.weight"):
                    t /= module.config.d_kv ** 0.5  # as the official fixtures' T5


def tokenizer_state(gen):
    m, k = MAE, TOK
    q, h, d, e = k["query_num"], k["mf_hidden"], k["dec_hidden"], k["code_dim"]
    p = (m["image_size"] // m["patch_size"]) ** 2
    sd = {}
    lin = lambda name, o, i: sd.update({name + ".weight": randn(gen, (o, i), i ** -0.5), name + ".bias": randn(gen, (o,), 0.05)})
    ln = lambda name, n: sd.update({name + ".weight": 1 + randn(gen, (n,), 0.1), name + ".bias": randn(gen, (n,), 0.05)})

    def vit(prefix, n, layers, inter):
        for i in range(layers):
            pre = f"{prefix}.layer.{i}."
            for x in ["query", "key", "value"]:
                lin(pre + "attention.attention." + x, n, n)
            lin(pre + "attention.output.dense", n, n)
            lin(pre + "intermediate.dense", inter, n)
            lin(pre + "output.dense", n, inter)
            ln(pre + "layernorm_before", n)
            ln(pre + "layernorm_after", n)

    sd["m_former.embeddings.latent_motion_token"] = randn(gen, (1, q, h), 0.5)
    sd["m_former.embeddings.sep_token"] = randn(gen, (1, 1, h), 0.5)
    sd["m_former.embeddings.position_embeddings"] = randn(gen, (1, q + 2 * (p + 1) + 1, h), 0.5)
    sd["m_former.embeddings.token_type_embeddings"] = randn(gen, (2, h), 0.5)
    lin("m_former.embeddings.projection", h, m["hidden_size"])
    vit("m_former.encoder", h, k["mf_layers"], k["mf_inter"])
    ln("m_former.layernorm", h)
    sd["vector_quantizer.embedding.weight"] = randn(gen, (k["codes"], e), 0.3)
    lin("vq_down_resampler.0", d, h)
    lin("vq_down_resampler.2", e, d)
    lin("vq_up_resampler.0", e, e)
    lin("vq_up_resampler.2", d, e)
    pe = "decoder.transformer.embeddings."
    sd[pe + "position_embeddings"] = randn(gen, (1, p, d), 0.5)
    sd[pe + "patch_embeddings.projection.weight"] = randn(gen, (d, 3, m["patch_size"], m["patch_size"]), (3 * m["patch_size"] ** 2) ** -0.5)
    sd[pe + "patch_embeddings.projection.bias"] = randn(gen, (d,), 0.05)
    lin(pe + "query_pooling_layer", d, q * d)
    vit("decoder.transformer.encoder", d, k["dec_layers"], k["dec_inter"])
    ln("decoder.transformer.layernorm", d)
    sd["decoder.decoder.0.weight"] = randn(gen, (3 * m["patch_size"] ** 2, d, 1, 1), d ** -0.5)
    sd["decoder.decoder.0.bias"] = randn(gen, (3 * m["patch_size"] ** 2,), 0.05)
    return sd


def write_tokenizer(folder, gen):
    src = open(os.path.join(FIX, "official/latent_motion_tokenizer/config.yaml")).read()
    m, k = MAE, TOK
    p = (m["image_size"] // m["patch_size"]) ** 2
    mf, rest = src.split("vector_quantizer:")
    vq, dec = rest.split("decoder:")
    sub = lambda text, key, v: re.sub(rf"(\n\s*{key}: )[^\s#]+", rf"\g<1>{v}", text, count=1)
    for key, v in [("query_num", k["query_num"]), ("input_hidden_size", m["hidden_size"]), ("num_patches", p + 1), ("hidden_size", k["mf_hidden"]),
                   ("intermediate_size", k["mf_inter"]), ("num_attention_heads", k["mf_heads"]), ("num_hidden_layers", k["mf_layers"])]:
        mf = sub(mf, key, v)
    mf = sub(mf, "codebook_dim", k["code_dim"])
    vq = sub(sub(vq, "n_e", k["codes"]), "e_dim", k["code_dim"])
    for key, v in [("query_num", k["query_num"]), ("hidden_size", k["dec_hidden"]), ("image_size", m["image_size"]), ("intermediate_size", k["dec_inter"]),
                   ("num_attention_heads", k["dec_heads"]), ("num_hidden_layers", k["dec_layers"]), ("patch_size", m["patch_size"]),
                   ("encoder_stride", m["patch_size"]), ("num_patches", p)]:
        dec = sub(dec, key, v)
    os.makedirs(folder)
    open(os.path.join(folder, "config.yaml"), "w").write(mf + "vector_quantizer:" + vq + "decoder:" + dec)
    torch.save(tokenizer_state(gen), os.path.join(folder, "pytorch_model.bin"))


def write_mae(folder):
    cfg = json.load(open(os.path.join(FIX, "official/vit-mae/config.json")))
    cfg.update(MAE)
    # The pre-training decoder is stored in the hub file but unused by Moto: kept small.
    cfg.update(decoder_hidden_size=20, decoder_num_hidden_layers=1, decoder_num_attention_heads=2, decoder_intermediate_size=36)
    c = transformers.ViTMAEConfig(**{k: v for k, v in cfg.items() if k not in ("architectures", "transformers_version", "torch_dtype")})
    model = transformers.ViTMAEForPreTraining(c)
    fill_random(model, 181)
    model.save_pretrained(folder, safe_serialization=False)
    pp = json.load(open(os.path.join(FIX, "official/vit-mae/preprocessor_config.json")))
    pp["size"] = MAE["image_size"]
    json.dump(pp, open(os.path.join(folder, "preprocessor_config.json"), "w"), indent=2)


def write_t5(folder):
    src = os.path.join(FIX, "official/t5")
    cfg = transformers.T5Config.from_pretrained(src)
    for k, v in T5.items():
        setattr(cfg, k, v)
    cfg.num_decoder_layers = 1  # unused by Moto
    model = transformers.T5ForConditionalGeneration(cfg)
    fill_random(model, 185)
    model.save_pretrained(folder)
    for f in ["special_tokens_map.json", "spiece.model", "tokenizer.json", "tokenizer_config.json"]:
        shutil.copy(os.path.join(src, f), folder)


def gpt_state(gen):
    g = GPT
    n, inner = g["n_embd"], 4 * g["n_embd"]
    sd = {}
    lin = lambda name, o, i, bias=True: sd.update({name + ".weight": randn(gen, (o, i), i ** -0.5), **({name + ".bias": randn(gen, (o,), 0.05)} if bias else {})})
    conv1d = lambda name, i, o: sd.update({name + ".weight": randn(gen, (i, o), i ** -0.5), name + ".bias": randn(gen, (o,), 0.05)})
    ln = lambda name: sd.update({name + ".weight": 1 + randn(gen, (n,), 0.1), name + ".bias": randn(gen, (n,), 0.05)})
    pre = "model_causal_transformer."
    sd[pre + "wte.weight"] = randn(gen, (1, n), 1.0)
    for i in range(g["n_layer"]):
        h = f"{pre}h.{i}."
        ln(h + "ln_1")
        sd[h + "attn.bias"] = torch.tril(torch.ones(g["n_positions"], g["n_positions"], dtype=torch.uint8))[None, None]
        sd[h + "attn.masked_bias"] = torch.tensor(-1e4)
        conv1d(h + "attn.c_attn", n, 3 * n)
        conv1d(h + "attn.c_proj", n, n)
        ln(h + "ln_2")
        conv1d(h + "mlp.c_fc", n, inner)
        conv1d(h + "mlp.c_proj", inner, n)
    ln(pre + "ln_f")
    sd["embed_condition.weight"] = randn(gen, (1, n), 1.0)
    lin("embed_lang", n, T5["d_model"])
    lin("embed_img", n, MAE["hidden_size"])
    lin("embed_patch", n, MAE["hidden_size"])
    sd["embed_latent_motion.weight"] = randn(gen, (g["codes"], n), 1.0)
    ln("embed_ln")
    sd["action_queries.weight"] = randn(gen, (1, n), 1.0)
    sd["action_chunk_queries.weight"] = randn(gen, (g["t"] * g["chunk"], n), 0.5)
    sd["latent_motion_queries.weight"] = randn(gen, (1, n), 1.0)
    lin("pred_latent_motion_head", g["codes"], n, bias=False)
    lin("pred_act_mlps.0", n // 2, n)
    lin("pred_act_mlps.1", n // 2, n // 2)
    lin("pred_arm_act", g["act_dim"] - 1, n // 2)
    lin("pred_gripper_act", 1, n // 2)
    return sd


def write_gpt(folder, gen):
    src = open(os.path.join(FIX, "official/moto_gpt_finetuned_rt1/config.yaml")).read()
    g = GPT
    sub = lambda text, key, v: re.sub(rf"(\n\s*{key}: )[^\s#]+", rf"\g<1>{v}", text, count=1)
    for key, v in [("n_embd", g["n_embd"]), ("n_layer", g["n_layer"]), ("n_head", g["n_head"]), ("n_positions", g["n_positions"]), ("act_dim", g["act_dim"]), ("hidden_size", g["n_embd"]),
                   ("sequence_length", g["t"]), ("chunk_size", g["chunk"]), ("per_latent_motion_len", g["per"]), ("latent_motion_codebook_size", g["codes"]),
                   ("img_feat_dim", MAE["hidden_size"]), ("patch_feat_dim", MAE["hidden_size"]), ("lang_feat_dim", T5["d_model"])]:
        src = sub(src, key, v)
    os.makedirs(folder)
    open(os.path.join(folder, "config.yaml"), "w").write(src)
    torch.save(gpt_state(gen), os.path.join(folder, "pytorch_model.bin"))


def main():
    import argparse
    global MAE, T5, TOK, GPT, OUT
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", choices=sorted(SIZES), default="variant")
    ap.add_argument("--out", default=OUT, help="folder to write (replaced); default tests/fixtures/variant")
    a = ap.parse_args()
    MAE, T5, TOK, GPT = (SIZES[a.sizes][k] for k in ("MAE", "T5", "TOK", "GPT"))
    OUT = a.out
    check_against_official()
    if os.path.exists(OUT):
        shutil.rmtree(OUT)
    o = os.path.join(OUT, "official")
    gen = torch.Generator().manual_seed(18)
    write_mae(os.path.join(o, "vit-mae"))
    write_t5(os.path.join(o, "t5"))
    write_tokenizer(os.path.join(o, "latent_motion_tokenizer"), gen)
    write_gpt(os.path.join(o, "moto_gpt_finetuned"), gen)
    # Expected outputs on other frames and another instruction than the official fixtures'.
    exp = {}
    tk = Tokenizer(os.path.join(o, "latent_motion_tokenizer"), os.path.join(o, "vit-mae"))
    pp = json.load(open(os.path.join(o, "vit-mae/preprocessor_config.json")))
    fr = torch.stack([preprocess(os.path.join(SAMPLES, f"{f}.png"), pp["size"], pp["image_mean"], pp["image_std"]) for f in VARIANT_FRAMES])
    r = tk.tokenize(fr)
    exp.update({"tokenizer.mae": r["mae"], "tokenizer.queries": r["queries"], "tokenizer.vq_down": r["vq_down"], "tokenizer.ids": r["ids"]})
    exp["tokenizer.recons"] = tk.decode(fr[:4], r["ids"])
    g = MotoGpt(os.path.join(o, "moto_gpt_finetuned"), os.path.join(o, "vit-mae"), os.path.join(o, "t5"))
    gen = torch.Generator().manual_seed(5)
    ids = torch.randint(0, GPT["codes"], (g.t, g.per), generator=gen)
    exp["gpt.ids"] = ids
    for mlmp in [1, 0]:
        p = g.prepare(fr[0], VARIANT_INSTRUCTION, mlmp)
        out = g.forward(p, ids)
        for k in ["stacked", "mask", "hidden", "logits", "arm", "gripper"]:
            exp[f"gpt.mlmp{mlmp}.{k}"] = out[k]
        if mlmp == 0:
            exp["gpt.language"], exp["gpt.t5"] = p["ids"][0], p["lang"][0]
            dec = torch.zeros(g.t, g.per, dtype=torch.long)
            for s in range(g.t):
                dec, lg = g.greedy_step(p, dec, s)
                exp[f"gpt.greedy.step{s}.logits"] = lg
            exp["gpt.greedy.ids"] = dec
            out = g.forward(p, dec)
            exp["gpt.greedy.arm"], exp["gpt.greedy.gripper"] = out["arm"], out["gripper"]
            beam = torch.zeros(g.t, g.per, dtype=torch.long)
            for s in range(g.t):
                beam = g.beam_step(p, beam, s, 4)
            exp["gpt.beam4.ids"] = beam
            exp["gpt.loglik"] = g.loglik(p, ids)
    # The smallest gap behind each kind of discrete decision (a test's ids are exact).
    z = exp["tokenizer.vq_down"].reshape(-1, TOK["code_dim"])
    e = tk.sd["vector_quantizer.embedding.weight"]
    d = ((z ** 2).sum(1, keepdim=True) + (e ** 2).sum(1) - 2 * z @ e.t()).sort(1).values
    lg = torch.cat([exp[f"gpt.greedy.step{s}.logits"] for s in range(g.t)]).sort(1, descending=True).values
    print(f"smallest gaps: VQ squared distance {(d[:, 1] - d[:, 0]).min().item():.3e}, greedy logits {(lg[:, 0] - lg[:, 1]).min().item():.3e}")
    exp = {k: v.detach().contiguous() for k, v in exp.items()}
    os.makedirs(os.path.join(OUT, "expected"))
    save_file(exp, os.path.join(OUT, "expected/variant.safetensors"))
    print("wrote", OUT, {k: tuple(v.shape) for k, v in exp.items()})


if __name__ == "__main__":
    main()
