"""Cutie as the four graphs of models/README.md: torch modules around Cutie's own sub-modules.

Shared by export.py (which traces them to ONNX) and check.py (which builds the same network to
run Cutie's official InferenceCore). Nothing here re-implements a Cutie layer: the wrappers call
the pixel encoder, key projection, mask encoder, pixel fuser, object-transformer blocks and mask
decoder of a `cutie.model.cutie.CUTIE`, and only re-arrange what lies between them so that each
graph has the contract's inputs and outputs (batch dimension dropped, K first, memory as flat
token tensors, the object transformer's last-block queries exposed).
"""

import os
import sys
from contextlib import contextmanager

import torch
import torch.nn as nn
import torch.nn.functional as F


def add_cutie_to_path(src):
    src = os.path.abspath(src)
    if not os.path.isdir(os.path.join(src, "cutie", "model")):
        sys.exit(f"{src}: not a Cutie checkout (no cutie/model)")
    if src not in sys.path:
        sys.path.insert(0, src)
    return src


@contextmanager
def _no_imagenet_download():
    """Cutie's ResNets load ImageNet weights from the network when built; a checkpoint (or the
    random weights we want) replaces them anyway, so build them with pretrained=False."""
    from cutie.model.utils import resnet

    saved = resnet.resnet18, resnet.resnet50

    def offline(fn):
        def build(*args, **kwargs):
            kwargs["pretrained"] = False
            return fn(*args, **kwargs)

        return build

    resnet.resnet18, resnet.resnet50 = offline(saved[0]), offline(saved[1])
    try:
        yield
    finally:
        resnet.resnet18, resnet.resnet50 = saved


def cutie_config(src, model):
    """Cutie's eval_config.yaml with model=`model`, in the memory mode OC-STORM runs (no long-term
    memory, mem_every 5, max_mem_frames 5, top_k 30, stagger_updates 5, all objects at once)."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from omegaconf import open_dict

    cfg_dir = os.path.join(os.path.abspath(src), "cutie", "config")
    GlobalHydra.instance().clear()
    with initialize_config_dir(version_base="1.3.2", config_dir=cfg_dir, job_name="octorm"):
        cfg = compose(config_name="eval_config", overrides=[f"model={model}"])
    with open_dict(cfg):
        cfg.use_long_term = False
        cfg.mem_every = 5
        cfg.max_mem_frames = 5
        cfg.top_k = 30
        cfg.stagger_updates = 5
        cfg.chunk_size = -1
        cfg.save_aux = False
        cfg.flip_aug = False
        cfg.max_internal_size = -1
        cfg.amp = False
    return cfg


def load_cutie(src, model="small", checkpoint=None, seed=0):
    """Returns (network, cfg). Without a checkpoint the weights are torch's default init under
    torch.manual_seed(seed) (deterministic for a given torch version).

    A checkpoint is loaded strictly (weights.py), not with Cutie's `load_weights`: that one
    loads non-strictly, so a wrapped checkpoint ({"network": state_dict, ...}) or another
    model's left every tensor at its random init and the export said nothing. Cutie's released
    weights are a plain state_dict; its trainer's checkpoints hold one under "weights"."""
    import weights

    add_cutie_to_path(src)
    from cutie.model.cutie import CUTIE

    cfg = cutie_config(src, model)
    torch.manual_seed(seed)
    with _no_imagenet_download():
        net = CUTIE(cfg)
    if checkpoint:
        state, layout = weights.load_state(
            checkpoint, expected="Cutie's weights: a state_dict (as cutie-small-mega.pth), or "
            'one under "weights", "network", "model" or "state_dict"')
        # Cutie's load_weights pads a single-object checkpoint's mask encoder with random
        # weights; an export must not hold random parts, so that is refused as a shape mismatch.
        weights.strict_load(net, state, checkpoint)
        print(f"{checkpoint}: {layout}, {len(state)} tensors, all loaded")
    return net.eval(), cfg


def dims_of(net, cfg):
    m = cfg.model
    return {
        "key": int(m.key_dim),
        "value": int(m.value_dim),
        "sensory": int(m.sensory_dim),
        "pixel": int(m.pixel_dim),
        "embed": int(m.embed_dim),
        "queries": int(m.object_transformer.num_queries),
        "feature_queries": 8,
        "ms": [int(x) for x in m.pixel_encoder.ms_dims],
        "stride": 16,
    }


# ------------------------------------------------------------------------------------------------
# Helpers written for the graphs (export-friendly forms of what Cutie does between modules).
# ------------------------------------------------------------------------------------------------

def prob_logits(prob, dim):
    """Cutie's `aggregate`: background = prod(1 - p), clamp, logit (no autocast context, so the
    exporter sees plain ops)."""
    bg = torch.prod(1 - prob, dim=dim, keepdim=True)
    q = torch.cat([bg, prob], dim).clamp(1e-7, 1 - 1e-7)
    return torch.log(q / (1 - q))


def foreground(aux_logits):
    """[B, K, h, w] aux logits -> bool [B, K, h, w]: where object k wins the argmax against the
    background and the other objects (ties count as a win, as upstream's `>=`)."""
    q = prob_logits(torch.sigmoid(aux_logits), dim=1)
    return q[:, 1:] >= q.max(dim=1, keepdim=True)[0]


def near_ties(aux_logits, eps=1e-3):
    """Per object, the pixels whose foreground decision is within eps of flipping: [B, K]. A
    count of foreground pixels may differ between two float implementations by at most this."""
    q = prob_logits(torch.sigmoid(aux_logits), dim=1)
    k = q.shape[1] - 1
    ties = []
    for i in range(k):
        others = torch.cat([q[:, :i + 1], q[:, i + 2:]], 1).max(dim=1)[0]
        ties.append(((q[:, i + 1] - others).abs() < eps).flatten(1).sum(-1))
    return torch.stack(ties, 1).to(torch.float32)


def guidance_mask(fg, num_heads, num_queries):
    """The object transformer's attention mask from a foreground map, True = blocked:
    [B*K*heads, Q, hw]. The first Q/2 queries may look only at the object, the rest only at
    everything else; a row blocked everywhere is opened (upstream does this with an in-place
    boolean index; here it is an elementwise `and`, which exports)."""
    b, k = fg.shape[:2]
    flat = fg.flatten(2)  # [B, K, hw]
    hw = flat.shape[-1]
    half = num_queries // 2
    fg_rows = (~flat)[:, :, None, None, :].expand(b, k, num_heads, half, hw)
    bg_rows = flat[:, :, None, None, :].expand(b, k, num_heads, half, hw)
    mask = torch.cat([fg_rows, bg_rows], dim=3).flatten(0, 2)
    fully_blocked = mask.all(dim=-1, keepdim=True)
    return mask & ~fully_blocked


class EncodeImage(nn.Module):
    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, image):
        ms, pix_feat = self.net.encode_image(image)
        key, shrinkage, selection = self.net.transform_key(ms[0])
        return ms[0], ms[1], ms[2], pix_feat, key, shrinkage, selection


class EncodeMask(nn.Module):
    """CUTIE.encode_mask with the mask encoder's body written out: upstream loops over object
    chunks with a Python range over K, which would freeze K in the exported graph."""

    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, image, pix_feat, sensory, masks):
        net, enc = self.net, self.net.mask_encoder
        x = (image - net.pixel_mean) / net.pixel_std
        m = masks.unsqueeze(0)  # [1, K, H, W]
        g = enc.distributor(x, torch.stack([m, net._get_others(m)], dim=2))  # [1, K, 5, H, W]
        k = g.shape[1]
        g = g.flatten(0, 1)
        g = enc.relu(enc.maxpool(enc.bn1(enc.conv1(g))))
        g = enc.layer3(enc.layer2(enc.layer1(g)))
        g = g.view(1, k, *g.shape[1:])
        value = enc.fuser(pix_feat, g)
        sensory_out = enc.sensory_update(value, sensory.unsqueeze(0))
        summary, _ = net.object_summarizer(m, value)
        return value[0], sensory_out[0], summary[0]


class ObjectTransformerWithQueries(nn.Module):
    """Runs Cutie's QueryTransformer block by block (its own modules), returning what its forward
    keeps to itself: the queries after the last block and the aux logits after the last block.
    The pixel positional encoding is a constant of the resolution, computed once here."""

    def __init__(self, ot, h, w):
        super().__init__()
        self.ot = ot
        pe = ot.spatial_pe(torch.zeros(1, ot.embed_dim, h, w))  # [1, h, w, C]
        ot.spatial_pe.cached_penc = None
        self.register_buffer("pixel_pe_const", pe.flatten(1, 2).detach().clone(), False)

    def forward(self, pixel, obj_memory):
        # pixel [1, K, C, h, w]; obj_memory [K, Q, C + 1] (running sums, area last)
        ot = self.ot
        values = obj_memory[:, :, :-1] / (obj_memory[:, :, -1:] + 1e-4)
        query = ot.query_init.weight.unsqueeze(0) + ot.summary_to_query_init(values)
        query_emb = ot.query_emb.weight.unsqueeze(0) + ot.summary_to_query_emb(values)
        pixel_emb = ot.pixel_emb_proj(pixel).flatten(3, 4).flatten(0, 1).transpose(1, 2)
        pixel_pe = self.pixel_pe_const + pixel_emb
        pixel = ot.pixel_init_proj(pixel)
        aux = ot.mask_pred[0](pixel).squeeze(2)
        for i, block in enumerate(ot.blocks):
            mask = guidance_mask(foreground(aux), ot.num_heads, ot.num_queries)
            query, pixel, _, _ = block(query, pixel, query_emb, pixel_pe, mask)
            aux = ot.mask_pred[i + 1](pixel).squeeze(2)
        return pixel, query, aux


class Readout(nn.Module):
    def __init__(self, net, h, w, top_k=30):
        super().__init__()
        from cutie.model.utils.memory_utils import get_similarity

        self.net = net
        self.top_k = top_k
        self.similarity = get_similarity
        self.transformer = ObjectTransformerWithQueries(net.object_transformer, h, w)

    def forward(self, key, selection, mem_key, mem_shrinkage, mem_value, pix_feat, sensory,
                last_mask, obj_memory):
        pixel, query, aux = self.features(key, selection, mem_key, mem_shrinkage, mem_value,
                                          pix_feat, sensory, last_mask, obj_memory)
        fg_pixels = foreground(aux).flatten(2).sum(-1).to(torch.float32)[0]
        return pixel[0], query, fg_pixels

    def features(self, key, selection, mem_key, mem_shrinkage, mem_value, pix_feat, sensory,
                 last_mask, obj_memory):
        h, w = key.shape[-2:]
        sim = self.similarity(mem_key.unsqueeze(0), mem_shrinkage.unsqueeze(0),
                              key.flatten(2), selection.flatten(2))  # [1, N, hw]
        n = sim.shape[1]
        top = torch.sym_min(self.top_k, n)
        values, indices = torch.topk(sim, k=top, dim=1)
        weights = torch.softmax(values, dim=1)
        affinity = torch.zeros_like(sim).scatter(1, indices, weights)
        k, cv = mem_value.shape[:2]
        visual = torch.matmul(mem_value.reshape(1, k * cv, n), affinity).reshape(1, k, cv, h, w)
        pixel = self.fuse(pix_feat, visual, sensory.unsqueeze(0), last_mask.unsqueeze(0))
        return self.transformer(pixel, obj_memory)

    def fuse(self, pix_feat, visual, sensory, last_mask):
        """CUTIE.pixel_fusion and PixelFeatureFuser.forward without the chunk loop over K."""
        net, fuser = self.net, self.net.pixel_fuser
        h, w = visual.shape[-2:]
        last = F.interpolate(last_mask, size=(h, w), mode="area")
        last = torch.stack([last, net._get_others(last)], dim=2)
        p16 = visual + fuser.sensory_compress(torch.cat([sensory, last], 2))
        return fuser.fuser(pix_feat, p16)


class Decode(nn.Module):
    """MaskDecoder.forward (with its sensory update) without the chunk loop over K."""

    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, f8, f4, readout, sensory):
        dec = self.net.mask_decoder
        f8, f4 = dec.decoder_feat_proc((f8, f4))
        p16 = readout.unsqueeze(0)  # [1, K, C, h, w]
        k = p16.shape[1]
        p8 = dec.up_16_8(p16, f8)
        p4 = dec.up_8_4(p8, f4)
        logits = dec.pred(F.relu(p4.flatten(0, 1)))  # [K, 1, 4h, 4w]
        p4 = torch.cat([p4, logits.view(1, k, 1, *logits.shape[-2:])], 2)
        sensory_out = dec.sensory_update([p16, p8, p4], sensory.unsqueeze(0))
        return logits[:, 0], sensory_out[0]


# ------------------------------------------------------------------------------------------------
# Upstream references (for the export's self-check): the same computations through Cutie's own
# functions, with forward hooks to read what the object transformer does not return.
# ------------------------------------------------------------------------------------------------

class TransformerTap:
    """Forward hooks on the last object-transformer block (its queries) and the last aux head
    (its logits)."""

    def __init__(self, net):
        ot = net.object_transformer
        self.query = None
        self.aux = None
        self.handles = [
            ot.blocks[-1].register_forward_hook(self._block),
            ot.mask_pred[-1].register_forward_hook(self._aux),
        ]

    def _block(self, module, args, output):
        self.query = output[0].detach()

    def _aux(self, module, args, output):
        self.aux = output.squeeze(2).detach()

    def near_ties(self):
        return near_ties(self.aux)

    def fg_pixels(self):
        return foreground(self.aux).flatten(2).sum(-1).to(torch.float32)

    def remove(self):
        for h in self.handles:
            h.remove()


def upstream_readout(net, feed, top_k=30):
    """Cutie's own path for the readout graph: get_similarity, do_softmax(top_k), readout by
    matmul, pixel_fusion, readout_query (QueryTransformer.forward), with hooks for query/fg."""
    from cutie.model.utils.memory_utils import do_softmax, get_similarity

    key, sel = feed["key"], feed["selection"]
    h, w = key.shape[-2:]
    sim = get_similarity(feed["mem_key"][None], feed["mem_shrinkage"][None], key.flatten(2),
                         sel.flatten(2))
    aff = do_softmax(sim, top_k=min(top_k, sim.shape[1]), inplace=False)
    k, cv, n = feed["mem_value"].shape
    visual = (feed["mem_value"].reshape(1, k * cv, n) @ aff).view(1, k, cv, h, w)
    pixel = net.pixel_fusion(feed["pix_feat"], visual, feed["sensory"][None],
                             feed["last_mask"][None])
    tap = TransformerTap(net)
    try:
        out, _ = net.readout_query(pixel, feed["obj_memory"][None, :, None])
    finally:
        tap.remove()
    return {"readout": out[0], "query": tap.query, "fg_pixels": tap.fg_pixels()[0],
            "fg_ties": tap.near_ties()[0]}
