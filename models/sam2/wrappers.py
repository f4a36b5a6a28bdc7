"""SAM2 as the five graphs of models/README.md: torch modules around the `sam2` package's own
sub-modules (image encoder, memory attention layers, SAM prompt encoder and mask decoder,
memory encoder, object-pointer heads).

Shared by export.py (which traces them to ONNX) and check.py (which builds the same network for
the official SAM2VideoPredictor). What is written here is the glue between those modules in the
contract's layout (K first, memory as [K, M, Cm, h, w] with its temporal index, pointers with
their frame offsets), plus one rewrite needed for export: rotary position encoding applied with
real cos/sin tables instead of complex tensors, and without the in-place slice assignment
upstream uses to skip the pointer tokens.
"""

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def config_path(name):
    """`sam2.1_hiera_s` -> the package's `configs/sam2.1/sam2.1_hiera_s.yaml`."""
    if name.endswith(".yaml") or "/" in name:
        return name
    folder = "sam2.1" if name.startswith("sam2.1") else "sam2"
    return f"configs/{folder}/{name}.yaml"


def load_sam2(config, checkpoint=None, seed=0, size=1024, postprocessing=True,
              object_score_bias=0.0):
    """The SAM2VideoPredictor of `config` at input size `size` on the CPU (its weights are the
    checkpoint's, or torch's default init under torch.manual_seed(seed)), plus
    `object_score_bias` on the object-score head (testing random weights). The graphs and the
    official predictor are both built this way, so random weights agree."""
    from sam2.build_sam import build_sam2_video_predictor

    if size % 32:
        raise SystemExit(f"--size {size}: SAM2's Hiera trunk and FPN need a multiple of 32")
    g = size // 16
    overrides = [
        f"++model.image_size={size}",
        f"++model.memory_attention.layer.self_attention.feat_sizes=[{g},{g}]",
        f"++model.memory_attention.layer.cross_attention.feat_sizes=[{g},{g}]",
    ]
    torch.manual_seed(seed)
    # Built without ckpt_path: build_sam's loader takes checkpoint["model"] (a bare KeyError for
    # a plain state_dict); the weights are loaded strictly below instead.
    model = build_sam2_video_predictor(config_path(config), ckpt_path=None, device="cpu",
                                       mode="eval", hydra_overrides_extra=overrides,
                                       apply_postprocessing=postprocessing)
    if checkpoint:
        import weights  # models/cutie/weights.py

        state, layout = weights.load_state(
            checkpoint, wrappers=("model",),
            expected='SAM2 weights: {"model": state_dict} as the released sam2.1_*.pt are, or '
            "a plain state_dict")
        weights.strict_load(model, state, checkpoint)
        print(f"{checkpoint}: {layout}, {len(state)} tensors, all loaded")
    if object_score_bias:
        # Random weights give every object-score logit about the same value (seed 0 at 512:
        # -0.05 for every object and frame), so every object is absent and a comparison passes
        # on all-zero features. A bias on the head's last layer makes objects present; the
        # export records it and check.py builds the official predictor with the same one.
        head = model.sam_mask_decoder.pred_obj_score_head
        last = head.layers[-1] if hasattr(head, "layers") else head
        with torch.no_grad():
            last.bias += object_score_bias
    # Warm the sine position-encoding caches eagerly (the exporter must not fill them).
    with torch.no_grad():
        model.forward_image(torch.zeros(1, 3, size, size))
        model.memory_encoder.position_encoding(torch.zeros(1, model.mem_dim, g, g))
    return model.eval()


def dims_of(model):
    return {"embed": int(model.hidden_dim), "mem": int(model.mem_dim),
            "pointer": int(model.hidden_dim), "stride": int(model.backbone_stride)}


def inference_of(model):
    return {"num_maskmem": int(model.num_maskmem),
            "max_obj_ptrs": int(model.max_obj_ptrs_in_encoder)}


# ------------------------------------------------------------------------------------------------

class EncodeImage(nn.Module):
    """Normalisation, trunk and neck, with the decoder's conv_s0/conv_s1 (SAM2Base.forward_image)."""

    def __init__(self, model):
        super().__init__()
        self.model = model
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), False)

    def forward(self, image):
        fpn = self.model.forward_image((image - self.mean) / self.std)["backbone_fpn"]
        return fpn[2], fpn[0], fpn[1]


def rope_tables(attn, g):
    """cos / sin [g*g, d/2] of a RoPEAttention on a g x g grid (its own compute_cis)."""
    cis = attn.compute_cis(end_x=g, end_y=g)
    return cis.real.float().contiguous(), cis.imag.float().contiguous()


def rotate(x, cos, sin):
    """Rotary encoding of x [..., T, d] where T is a multiple of cos's rows [L, d/2]: pairs
    (x[2i], x[2i+1]) rotated by the angle of token (t mod L) -- upstream's complex product, with
    its repeat of the frequencies for memories of several frames."""
    *lead, t, d = x.shape
    L = cos.shape[0]
    pairs = x.reshape(*lead, t // L, L, d // 2, 2)
    a, b = pairs[..., 0], pairs[..., 1]
    out = torch.stack([a * cos - b * sin, a * sin + b * cos], dim=-1)
    return out.reshape(*lead, t, d)


def rope_attention(attn, q, k, v, cos, sin, num_k_exclude_rope=0):
    """RoPEAttention.forward with real-valued rotation and the last num_k_exclude_rope keys
    (object pointers) left unrotated by concatenation."""
    q = attn._separate_heads(attn.q_proj(q), attn.num_heads)
    k = attn._separate_heads(attn.k_proj(k), attn.num_heads)
    v = attn._separate_heads(attn.v_proj(v), attn.num_heads)
    q = rotate(q, cos, sin)
    n_rope = k.shape[-2] - num_k_exclude_rope
    k = torch.cat([rotate(k[:, :, :n_rope], cos, sin), k[:, :, n_rope:]], dim=2)
    out = F.scaled_dot_product_attention(q, k, v)
    return attn.out_proj(attn._recombine_heads(out))


class MemoryAttention(nn.Module):
    """SAM2Base._prepare_memory_conditioned_features for a tracking frame, from memories and
    pointers the host gathered: spatial memories with their sine position encoding plus
    maskmem_tpos_enc[memory_tpos]; pointers split into mem-dim tokens with the sine temporal
    encoding of ptr_offsets / (max_obj_ptrs - 1) through obj_ptr_tpos_proj; then the memory
    attention layers (their own modules) with real-valued RoPE."""

    def __init__(self, model, g):
        super().__init__()
        self.model = model
        self.g = g
        with torch.no_grad():
            c, cm = model.hidden_dim, model.mem_dim
            curr_pos = model.image_encoder.neck.position_encoding(torch.zeros(1, c, g, g))
            mem_pos = model.memory_encoder.position_encoding(torch.zeros(1, cm, g, g))
        self.register_buffer("curr_pos", curr_pos.flatten(2).transpose(1, 2).clone(), False)
        self.register_buffer("mem_pos", mem_pos.flatten(2).transpose(1, 2).clone(), False)
        layer = model.memory_attention.layers[0]
        self_cos, self_sin = rope_tables(layer.self_attn, g)
        cross_cos, cross_sin = rope_tables(layer.cross_attn_image, g)
        self.register_buffer("self_cos", self_cos, False)
        self.register_buffer("self_sin", self_sin, False)
        self.register_buffer("cross_cos", cross_cos, False)
        self.register_buffer("cross_sin", cross_sin, False)
        self.t_diff_max = model.max_obj_ptrs_in_encoder - 1
        self.split = c // cm

    def layer(self, layer, tgt, memory, pos, query_pos, num_k_exclude_rope):
        # MemoryAttentionLayer.forward, calling rope_attention for its two attentions
        tgt2 = layer.norm1(tgt)
        qk = tgt2 + query_pos if layer.pos_enc_at_attn else tgt2
        tgt = tgt + layer.dropout1(rope_attention(layer.self_attn, qk, qk, tgt2, self.self_cos,
                                                  self.self_sin))
        tgt2 = layer.norm2(tgt)
        tgt2 = rope_attention(
            layer.cross_attn_image,
            tgt2 + query_pos if layer.pos_enc_at_cross_attn_queries else tgt2,
            memory + pos if layer.pos_enc_at_cross_attn_keys else memory,
            memory, self.cross_cos, self.cross_sin, num_k_exclude_rope)
        tgt = tgt + layer.dropout2(tgt2)
        tgt2 = layer.norm3(tgt)
        tgt2 = layer.linear2(layer.dropout(layer.activation(layer.linear1(tgt2))))
        return tgt + layer.dropout3(tgt2)

    def forward(self, vision_feat, memory, memory_tpos, obj_ptrs, ptr_offsets):
        model, ma = self.model, self.model.memory_attention
        k, m, cm, g, _ = memory.shape
        p, c = obj_ptrs.shape[1], vision_feat.shape[1]
        hw = g * g
        # spatial memories: [K, M*hw, Cm], frame by frame, row-major
        mem = memory.permute(0, 1, 3, 4, 2).reshape(k, m * hw, cm)
        tpos = model.maskmem_tpos_enc[memory_tpos].reshape(1, m, 1, cm)
        mem_pos = (self.mem_pos.unsqueeze(1) + tpos).reshape(1, m * hw, cm)
        # object pointers: each split into `split` tokens of Cm
        ptr = obj_ptrs.reshape(k, p * self.split, cm)
        from sam2.modeling.sam2_utils import get_1d_sine_pe

        t = ptr_offsets.to(torch.float32) / self.t_diff_max
        ptr_pos = model.obj_ptr_tpos_proj(get_1d_sine_pe(t, dim=c))  # [P, Cm]
        ptr_pos = ptr_pos.repeat_interleave(self.split, dim=0).unsqueeze(0)
        tokens = torch.cat([mem, ptr], dim=1)
        pos = torch.cat([mem_pos, ptr_pos], dim=1).expand(k, -1, -1)
        # MemoryAttention.forward (batch first)
        curr = vision_feat.flatten(2).transpose(1, 2).expand(k, -1, -1)
        out = curr + 0.1 * self.curr_pos if ma.pos_enc_at_input else curr
        for layer in ma.layers:
            out = self.layer(layer, out, tokens, pos, self.curr_pos, p * self.split)
        out = ma.norm(out)
        return out.transpose(1, 2).reshape(k, c, g, g)


class Decode(nn.Module):
    """SAM2Base._forward_sam_heads on a tracking frame: no prompt, multimask output, the best-IoU
    mask and its token's pointer, no-object gating (masks at -1024, pointer no_obj_ptr)."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, fused_feat, high_res_0, high_res_1):
        k = fused_feat.shape[0]
        hr = [high_res_0.expand(k, -1, -1, -1), high_res_1.expand(k, -1, -1, -1)]
        out = self.model._forward_sam_heads(backbone_features=fused_feat, high_res_features=hr,
                                            multimask_output=True)
        return out[3][:, 0], out[5], out[6][:, 0]


class EncodeMemory(nn.Module):
    """SAM2Base._encode_new_memory from the mask probability: x20 - 10, the memory encoder,
    no_obj_embed_spatial where the object score is <= 0."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, vision_feat, mask, object_score):
        model = self.model
        k = mask.shape[0]
        m = mask.unsqueeze(1) * model.sigmoid_scale_for_mem_enc + model.sigmoid_bias_for_mem_enc
        feats = model.memory_encoder(vision_feat.expand(k, -1, -1, -1), m,
                                     skip_mask_sigmoid=True)["vision_features"]
        if model.no_obj_embed_spatial is not None:
            absent = (object_score <= 0).to(feats.dtype).view(k, 1, 1, 1)
            feats = feats + absent * model.no_obj_embed_spatial.view(1, -1, 1, 1)
        return feats


def prompt_memory_mask(model, mask):
    """The mask SAM2VideoPredictor encodes into an annotation frame's memory, from the binary
    mask [K, S, S]: _use_mask_as_output's low-resolution logits (mask x20 - 10, antialiased
    bilinear to S/4), upsampled bilinearly to S as propagate_in_video_preflight does, then
    binarised (> 0) when the model binarises masks from prompts (the predictor's
    post-processing default), else through a sigmoid. What the host computes itself
    (src/objects/sam2.rs); export.py compares this with upstream's own path."""
    s = mask.shape[-1]
    hi = mask.unsqueeze(1) * 20.0 - 10.0
    low = F.interpolate(hi, size=(s // 4, s // 4), mode="bilinear", align_corners=False,
                        antialias=True)
    up = F.interpolate(low, size=(s, s), mode="bilinear", align_corners=False)[:, 0]
    if model.binarize_mask_from_pts_for_mem_enc:
        return (up > 0).to(mask.dtype)
    return torch.sigmoid(up)


class Prompt(nn.Module):
    """The pointer of SAM2Base._use_mask_as_output: the SAM heads on the raw feature with
    mask_downsample(mask) as the dense prompt (single-mask output, as upstream), gated by its own
    object score inside the heads and then by the mask holding any pixel."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, vision_feat, high_res_0, high_res_1, mask):
        model = self.model
        k = mask.shape[0]
        hr = [high_res_0.expand(k, -1, -1, -1), high_res_1.expand(k, -1, -1, -1)]
        out = model._forward_sam_heads(backbone_features=vision_feat.expand(k, -1, -1, -1),
                                       mask_inputs=model.mask_downsample(mask.unsqueeze(1)),
                                       high_res_features=hr)
        ptr = out[5]
        if model.pred_obj_scores:
            appearing = (mask.flatten(1) > 0).any(dim=1, keepdim=True).to(ptr.dtype)
            if model.fixed_no_obj_ptr:
                ptr = appearing * ptr
            ptr = ptr + (1 - appearing) * model.no_obj_ptr
        return ptr
