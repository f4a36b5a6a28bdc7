//! SAM2 as ONNX graphs, with its video memory in the host, as `SAM2VideoPredictor` keeps it
//! (the contract and the step are in `models/README.md`, section "SAM2").
//!
//! The annotation frames are SAM2's conditioning frames: each gives every object a memory and
//! an object pointer, kept for the whole run. An episode is tracked as if it continued the
//! prompt video: memory attention reads the conditioning frames and the 6 most recent frames of
//! the episode, and the pointers of the conditioning frames and the 15 most recent frames. Each
//! object is tracked independently (SAM2's per-object state), batched over K in every graph.
//! The object feature is the 256-d object pointer, zero when the object-score logit is not
//! positive. OC-STORM itself has no SAM2 extractor: this pairing is the paper's alternative.
//!
//! As upstream (and by default): every frame's memory is rounded to bfloat16 when it is
//! stored, as `SAM2VideoPredictor` stores `maskmem_features`
//! (`objects.onnx.sam2_fp32_memory` keeps float32); an annotation frame's memory is encoded
//! from the mask's round trip through the prompt path, x20 - 10, antialiased bilinear down to
//! S/4, bilinear back up to S, `> 0` (`objects.onnx.sam2_binary_prompt_mask` encodes the binary
//! mask itself). The pointer and the ±10 object score of an annotation frame come from the
//! binary mask either way, as upstream's.
//!
//! Every frame adds a memory, and every memory frame's temporal position moves one step back,
//! so `memory_attention`'s memory and pointer inputs are rebuilt once a frame (and after a
//! reset), and bound once; the frame's features go from graph to graph as `ort` tensors (on CUDA,
//! without leaving the GPU).

use super::annotation::AnnotationSet;
use super::extractor::{ExtractError, ObjectExtractor, ObjectFrame};
use super::onnx::{
    self, Backend, Dim, Graph, Manifest, OnnxError, Place, Preprocess, f32_port, i64_port,
};
use crate::config::OnnxSection;
use crate::env::Frame;
use ort::value::Tensor;
use serde::Deserialize;
use std::collections::VecDeque;
use std::path::Path;

/// `dims` of a SAM2 manifest.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Sam2Dims {
    pub embed: usize,
    pub mem: usize,
    pub pointer: usize,
    pub stride: usize,
}

/// `inference` of a SAM2 manifest.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Sam2Inference {
    pub num_maskmem: usize,
    pub max_obj_ptrs: usize,
}

/// What one frame leaves in memory: `maskmem [K, Cm, h, w]`, `ptr [K, pointer]`, both
/// [`Place::Host`] outputs kept as they came (the memory input is concatenated on the host).
#[derive(Debug)]
struct Memory {
    maskmem: Tensor<f32>,
    ptr: Tensor<f32>,
    /// Frame index (annotation frames 0..n, then episode frames n..).
    index: i64,
}

/// `encode_image`'s outputs, left where the graph put them.
struct ImageFeatures {
    vision: Tensor<f32>,
    high_res_0: Tensor<f32>,
    high_res_1: Tensor<f32>,
}

pub struct Sam2Extractor {
    names: Vec<String>,
    dims: Sam2Dims,
    inference: Sam2Inference,
    prep: Preprocess,
    side: usize,
    grid: usize,
    encode_image: Graph,
    memory_attention: Graph,
    decode: Graph,
    encode_memory: Graph,
    prompt_graph: Graph,
    conditioning: Vec<Memory>,
    /// Newest last; at most `max_obj_ptrs - 1` frames (the memory reads the last
    /// `num_maskmem - 1` of them).
    recent: VecDeque<Memory>,
    /// The memory inputs bound to `memory_attention` no longer match the memory.
    memory_stale: bool,
    /// How often they were rebuilt, for tests.
    memory_rebuilds: usize,
    /// Index of the next frame.
    next_index: i64,
    /// Round each stored memory to bfloat16 (upstream's storage).
    bf16_memory: bool,
    /// Encode an annotation frame's memory from its binary mask, not from the round trip.
    binary_prompt_mask: bool,
    describe: String,
}

impl std::fmt::Debug for Sam2Extractor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.describe)
    }
}

impl Sam2Extractor {
    pub fn new(
        set: &AnnotationSet,
        model_dir: &Path,
        section: &OnnxSection,
    ) -> Result<Self, OnnxError> {
        let manifest = Manifest::load(model_dir, "sam2")?;
        let dims: Sam2Dims = manifest.block(model_dir, "dims")?;
        let inference: Sam2Inference = manifest.block(model_dir, "inference")?;
        let bad = |message: String| OnnxError::Manifest {
            path: model_dir.join("manifest.json"),
            message,
        };
        let [rh, rw] = manifest.resolution;
        if manifest.frame != manifest.resolution {
            return Err(bad(format!(
                "frame {:?} must equal resolution {:?}: SAM2 takes the whole frame, resized",
                manifest.frame, manifest.resolution
            )));
        }
        // Hiera's stride-32 stage and the neck's x2 top-down step need twice the stride.
        if rh != rw || dims.stride == 0 || rh % (2 * dims.stride) != 0 {
            return Err(bad(format!(
                "resolution {rh}x{rw} must be square and a multiple of twice the stride {}",
                dims.stride
            )));
        }
        if dims.pointer != manifest.feature_dim {
            return Err(bad(format!(
                "feature_dim {} is not dims.pointer {}",
                manifest.feature_dim, dims.pointer
            )));
        }
        if inference.num_maskmem < 1 || inference.max_obj_ptrs < 1 {
            return Err(bad(
                "inference.num_maskmem and inference.max_obj_ptrs must be at least 1".into(),
            ));
        }
        let k = set.names().len();
        let mut backend = Backend::new(section)?;
        let (s, g) = (rh, rh / dims.stride);
        use Dim::{Any, Is};
        let vision = f32_port("vision_feat", &[Is(1), Is(dims.embed), Is(g), Is(g)]);
        let hr0 = f32_port("high_res_0", &[Is(1), Is(32), Is(4 * g), Is(4 * g)]);
        let hr1 = f32_port("high_res_1", &[Is(1), Is(64), Is(2 * g), Is(2 * g)]);
        let fused = f32_port("fused_feat", &[Is(k), Is(dims.embed), Is(g), Is(g)]);
        let mask = f32_port("mask", &[Is(k), Is(s), Is(s)]);
        let ptr = f32_port("obj_ptr", &[Is(k), Is(dims.pointer)]);
        let score = f32_port("object_score", &[Is(k)]);
        let mut load = |name, inputs: &[onnx::Port], outputs: &[onnx::Port]| {
            Graph::load(
                &mut backend,
                section,
                &manifest,
                model_dir,
                name,
                inputs,
                outputs,
            )
        };
        let encode_image = load(
            "encode_image",
            &[f32_port("image", &[Is(1), Is(3), Is(s), Is(s)])],
            &[vision.clone(), hr0.clone(), hr1.clone()],
        )?;
        let memory_attention = load(
            "memory_attention",
            &[
                vision.clone(),
                f32_port("memory", &[Is(k), Any, Is(dims.mem), Is(g), Is(g)]),
                i64_port("memory_tpos", &[Any]),
                f32_port("obj_ptrs", &[Is(k), Any, Is(dims.pointer)]),
                i64_port("ptr_offsets", &[Any]),
            ],
            std::slice::from_ref(&fused),
        )?;
        let decode = load(
            "decode",
            &[fused, hr0.clone(), hr1.clone()],
            &[
                f32_port("mask_logits", &[Is(k), Is(4 * g), Is(4 * g)]),
                ptr.clone(),
                score.clone(),
            ],
        )?;
        let encode_memory = load(
            "encode_memory",
            &[vision.clone(), mask.clone(), score],
            &[f32_port("maskmem", &[Is(k), Is(dims.mem), Is(g), Is(g)])],
        )?;
        let prompt_graph = load("prompt", &[vision, hr0, hr1, mask], &[ptr])?;
        let describe = format!(
            "sam2 ({}, {} objects, {s}x{s} input, {} conditioning frames, {} memory frames, {} pointers, {} memory, {} prompt masks for memory, {})",
            model_dir.display(),
            k,
            set.frames.len(),
            inference.num_maskmem,
            inference.max_obj_ptrs,
            if section.sam2_fp32_memory {
                "fp32"
            } else {
                "bf16"
            },
            if section.sam2_binary_prompt_mask {
                "binary"
            } else {
                "round-trip"
            },
            backend.describe()
        );
        let mut me = Self {
            names: set.names().to_vec(),
            dims,
            inference,
            prep: Preprocess::new(&manifest),
            side: s,
            grid: g,
            encode_image,
            memory_attention,
            decode,
            encode_memory,
            prompt_graph,
            conditioning: Vec::new(),
            recent: VecDeque::new(),
            memory_stale: true,
            memory_rebuilds: 0,
            next_index: 0,
            bf16_memory: !section.sam2_fp32_memory,
            binary_prompt_mask: section.sam2_binary_prompt_mask,
            describe,
        };
        for a in &set.frames {
            me.prompt(&a.frame, &a.mask)?;
        }
        me.reset_state();
        Ok(me)
    }

    fn k(&self) -> usize {
        self.names.len()
    }

    /// How often `memory_attention`'s memory and pointer inputs were rebuilt and rebound: once
    /// per tracked frame, since each frame changes the memory (the previous frame's memory, the
    /// prompt's or a reset), and never twice for one frame.
    pub fn memory_rebuilds(&self) -> usize {
        self.memory_rebuilds
    }

    fn encode(&mut self, frame: &Frame) -> Result<ImageFeatures, OnnxError> {
        let (s, g, c) = (self.side, self.grid, self.dims.embed);
        let image = onnx::tensor(&[1, 3, s, s], self.prep.image(frame))?;
        let graph = &mut self.encode_image;
        graph.bind("image", &image)?;
        let out = graph.run(&[
            ("vision_feat", &[1, c, g, g], Place::Device),
            ("high_res_0", &[1, 32, 4 * g, 4 * g], Place::Device),
            ("high_res_1", &[1, 64, 2 * g, 2 * g], Place::Device),
        ])?;
        let [vision, high_res_0, high_res_1]: [Tensor<f32>; 3] =
            out.try_into().expect("three outputs");
        Ok(ImageFeatures {
            vision,
            high_res_0,
            high_res_1,
        })
    }

    /// # Shapes
    /// - `mask`: `[K, S, S]`, probabilities
    /// - `score`: `[K]`
    /// - returns `maskmem`: `[K, Cm, h, w]`
    fn memorise(
        &mut self,
        feats: &ImageFeatures,
        mask: &Tensor<f32>,
        score: &Tensor<f32>,
    ) -> Result<Tensor<f32>, OnnxError> {
        let (g, k) = (self.grid, self.k());
        let mem = self.dims.mem;
        let graph = &mut self.encode_memory;
        graph.bind("vision_feat", &feats.vision)?;
        graph.bind("mask", mask)?;
        graph.bind("object_score", score)?;
        let out = graph.run(&[("maskmem", &[k, mem, g, g], Place::Host)])?;
        self.memory_stale = true;
        let maskmem = out.into_iter().next().expect("one output");
        if !self.bf16_memory {
            return Ok(maskmem);
        }
        let rounded = onnx::host(&maskmem)?
            .iter()
            .map(|&x| round_bf16(x))
            .collect();
        onnx::tensor(&[k, mem, g, g], rounded)
    }

    /// One annotation frame: a conditioning frame with given masks.
    fn prompt(&mut self, frame: &Frame, mask: &super::annotation::Mask) -> Result<(), OnnxError> {
        let (s, k) = (self.side, self.k());
        let feats = self.encode(frame)?;
        let masks = self.prep.masks(mask, k);
        let score: Vec<f32> = (0..k)
            .map(|o| {
                if masks[o * s * s..(o + 1) * s * s].iter().any(|&v| v > 0.0) {
                    10.0
                } else {
                    -10.0
                }
            })
            .collect();
        let memory_masks = if self.binary_prompt_mask {
            None
        } else {
            Some(onnx::tensor(&[k, s, s], prompt_memory_masks(&masks, k, s))?)
        };
        let masks = onnx::tensor(&[k, s, s], masks)?;
        let pd = self.dims.pointer;
        let graph = &mut self.prompt_graph;
        graph.bind("vision_feat", &feats.vision)?;
        graph.bind("high_res_0", &feats.high_res_0)?;
        graph.bind("high_res_1", &feats.high_res_1)?;
        graph.bind("mask", &masks)?;
        let out = graph.run(&[("obj_ptr", &[k, pd], Place::Host)])?;
        let ptr = out.into_iter().next().expect("one output");
        let maskmem = self.memorise(
            &feats,
            memory_masks.as_ref().unwrap_or(&masks),
            &onnx::tensor(&[k], score)?,
        )?;
        self.conditioning.push(Memory {
            maskmem,
            ptr,
            index: self.conditioning.len() as i64,
        });
        Ok(())
    }

    fn reset_state(&mut self) {
        self.recent.clear();
        self.next_index = self.conditioning.len() as i64;
        // The conditioning pointers' offsets count from the frame index, which starts over.
        self.memory_stale = true;
    }

    /// Binds `memory_attention`'s memory and pointer inputs for frame `index`: every
    /// conditioning frame, then the recent frames 1..num_maskmem-1 steps back (memory) and
    /// 1..max_obj_ptrs-1 steps back (pointers).
    fn rebuild_memory(&mut self, index: i64) -> Result<(), OnnxError> {
        let (g, k) = (self.grid, self.k());
        let (cm, pd) = (self.dims.mem, self.dims.pointer);
        let cond_tpos = self.inference.num_maskmem as i64 - 1;
        let mut mem_frames: Vec<(&Memory, i64)> =
            self.conditioning.iter().map(|m| (m, cond_tpos)).collect();
        let mut ptr_frames: Vec<(&Memory, i64)> = self
            .conditioning
            .iter()
            .map(|m| (m, index - m.index))
            .collect();
        for m in self.recent.iter().rev() {
            let back = index - m.index;
            if back >= 1 && back < self.inference.num_maskmem as i64 {
                mem_frames.push((m, back - 1));
            }
            if back >= 1 && back < self.inference.max_obj_ptrs as i64 {
                ptr_frames.push((m, back));
            }
        }
        let (nm, np) = (mem_frames.len(), ptr_frames.len());
        let per_mem = cm * g * g;
        let mut memory = vec![0.0f32; k * nm * per_mem];
        for (j, (m, _)) in mem_frames.iter().enumerate() {
            let maskmem = onnx::host(&m.maskmem)?;
            for o in 0..k {
                memory[(o * nm + j) * per_mem..(o * nm + j + 1) * per_mem]
                    .copy_from_slice(&maskmem[o * per_mem..(o + 1) * per_mem]);
            }
        }
        let tpos: Vec<i64> = mem_frames.iter().map(|&(_, t)| t).collect();
        let mut ptrs = vec![0.0f32; k * np * pd];
        for (j, (m, _)) in ptr_frames.iter().enumerate() {
            let ptr = onnx::host(&m.ptr)?;
            for o in 0..k {
                ptrs[(o * np + j) * pd..(o * np + j + 1) * pd]
                    .copy_from_slice(&ptr[o * pd..(o + 1) * pd]);
            }
        }
        let offsets: Vec<i64> = ptr_frames.iter().map(|&(_, t)| t).collect();
        let graph = &mut self.memory_attention;
        graph.bind("memory", &onnx::tensor(&[k, nm, cm, g, g], memory)?)?;
        graph.bind("memory_tpos", &onnx::tensor_i64(&[nm], tpos)?)?;
        graph.bind("obj_ptrs", &onnx::tensor(&[k, np, pd], ptrs)?)?;
        graph.bind("ptr_offsets", &onnx::tensor_i64(&[np], offsets)?)?;
        self.memory_stale = false;
        self.memory_rebuilds += 1;
        Ok(())
    }

    fn step(&mut self, frame: &Frame) -> Result<ObjectFrame, OnnxError> {
        let (s, g, k) = (self.side, self.grid, self.k());
        let (pd, c) = (self.dims.pointer, self.dims.embed);
        let index = self.next_index;
        self.next_index += 1;
        let feats = self.encode(frame)?;
        if self.memory_stale {
            self.rebuild_memory(index)?;
        }

        let graph = &mut self.memory_attention;
        graph.bind("vision_feat", &feats.vision)?;
        let out = graph.run(&[("fused_feat", &[k, c, g, g], Place::Device)])?;
        let fused = out.into_iter().next().expect("one output");

        let graph = &mut self.decode;
        graph.bind("fused_feat", &fused)?;
        graph.bind("high_res_0", &feats.high_res_0)?;
        graph.bind("high_res_1", &feats.high_res_1)?;
        let out = graph.run(&[
            ("mask_logits", &[k, 4 * g, 4 * g], Place::Host),
            ("obj_ptr", &[k, pd], Place::Host),
            ("object_score", &[k], Place::Host),
        ])?;
        let [logits, ptr, score]: [Tensor<f32>; 3] = out.try_into().expect("three outputs");

        let low = 16 * g * g;
        let mut mask = vec![0.0f32; k * s * s];
        {
            let logits = onnx::host(&logits)?;
            for o in 0..k {
                onnx::bilinear(
                    &logits[o * low..(o + 1) * low],
                    4 * g,
                    4 * g,
                    s,
                    s,
                    &mut mask[o * s * s..(o + 1) * s * s],
                );
            }
        }
        // Class maps for the overlay (background logit 0: an object owns a pixel where its
        // logit is positive and highest), taken before the sigmoid for memory.
        let mut classes = vec![0.0f32; (k + 1) * s * s];
        classes[s * s..].copy_from_slice(&mask);
        for v in &mut mask {
            *v = onnx::sigmoid(*v);
        }
        let mask = onnx::tensor(&[k, s, s], mask)?;
        let maskmem = self.memorise(&feats, &mask, &score)?;

        let mut objs = ObjectFrame::new(k, pd);
        {
            let (ptr, score) = (onnx::host(&ptr)?, onnx::host(&score)?);
            for o in 0..k {
                if score[o] > 0.0 {
                    objs.present[o] = true;
                    objs.features[o * pd..(o + 1) * pd].copy_from_slice(&ptr[o * pd..(o + 1) * pd]);
                }
            }
        }
        self.recent.push_back(Memory {
            maskmem,
            ptr,
            index,
        });
        while self.recent.len() >= self.inference.max_obj_ptrs.max(self.inference.num_maskmem) {
            self.recent.pop_front();
        }
        objs.set_mask(
            self.prep
                .id_mask(&classes, k + 1, frame.width, frame.height),
        );
        Ok(objs)
    }
}

/// `x` rounded to the nearest bfloat16 (ties to even), as a float32: what
/// `tensor.to(torch.bfloat16)` keeps (NaN stays NaN).
fn round_bf16(x: f32) -> f32 {
    if x.is_nan() {
        return x;
    }
    let b = x.to_bits();
    f32::from_bits(b.wrapping_add(0x7fff + ((b >> 16) & 1)) & 0xffff_0000)
}

/// Rows (or columns) of PyTorch's antialiased bilinear resize from `src` to `dst` samples
/// (`interpolate(..., mode="bilinear", antialias=True, align_corners=False)`): per output
/// sample the first source index and the normalised triangle-filter weights, computed in
/// float32 in upstream's order.
fn antialias_taps(dst: usize, src: usize) -> Vec<(usize, Vec<f32>)> {
    let scale = src as f32 / dst as f32;
    let (support, invscale) = if scale >= 1.0 {
        (scale, 1.0 / scale)
    } else {
        (1.0, 1.0)
    };
    (0..dst)
        .map(|i| {
            let center = scale * (i as f32 + 0.5);
            // Truncation toward zero, as C++'s static_cast<int64_t>.
            let lo = ((center - support + 0.5) as i64).max(0) as usize;
            let hi = ((center + support + 0.5) as i64).min(src as i64) as usize;
            let mut w: Vec<f32> = (lo..hi)
                .map(|j| {
                    let x = ((j as f32 - center + 0.5) * invscale).abs();
                    if x < 1.0 { 1.0 - x } else { 0.0 }
                })
                .collect();
            let total: f32 = w.iter().sum();
            if total != 0.0 {
                w.iter_mut().for_each(|v| *v /= total);
            }
            (lo, w)
        })
        .collect()
}

/// Antialiased bilinear resize of one `sh x sw` plane to `dh x dw`: along rows first, then
/// along columns, each output the weighted sum of its taps in order.
fn antialiased(src: &[f32], sh: usize, sw: usize, dh: usize, dw: usize) -> Vec<f32> {
    let cols = antialias_taps(dw, sw);
    let rows = antialias_taps(dh, sh);
    let mut across = vec![0.0f32; sh * dw];
    for y in 0..sh {
        for (x, (lo, w)) in cols.iter().enumerate() {
            across[y * dw + x] = w
                .iter()
                .enumerate()
                .map(|(j, &wj)| src[y * sw + lo + j] * wj)
                .fold(0.0, |acc, v| acc + v);
        }
    }
    let mut out = vec![0.0f32; dh * dw];
    for (y, (lo, w)) in rows.iter().enumerate() {
        for x in 0..dw {
            out[y * dw + x] = w
                .iter()
                .enumerate()
                .map(|(j, &wj)| across[(lo + j) * dw + x] * wj)
                .fold(0.0, |acc, v| acc + v);
        }
    }
    out
}

/// The masks upstream encodes into an annotation frame's memory, from binary masks `[K, S, S]`:
/// `_use_mask_as_output`'s low-resolution logits (x20 - 10, antialiased to S/4), upsampled
/// bilinearly to S as `propagate_in_video_preflight` does, binarised (`> 0`) as the predictor's
/// post-processing (`binarize_mask_from_pts_for_mem_enc`) does. A thin part of an object can
/// vanish and a corner round off on the way, which is the point: the memory upstream attends to
/// is this mask's.
fn prompt_memory_masks(masks: &[f32], k: usize, s: usize) -> Vec<f32> {
    let q = s / 4;
    let mut out = vec![0.0f32; k * s * s];
    let mut up = vec![0.0f32; s * s];
    for o in 0..k {
        let logits: Vec<f32> = masks[o * s * s..(o + 1) * s * s]
            .iter()
            .map(|&m| m * 20.0 - 10.0)
            .collect();
        let low = antialiased(&logits, s, s, q, q);
        onnx::bilinear(&low, q, q, s, s, &mut up);
        for (d, &v) in out[o * s * s..(o + 1) * s * s].iter_mut().zip(&up) {
            *d = if v > 0.0 { 1.0 } else { 0.0 };
        }
    }
    out
}

impl ObjectExtractor for Sam2Extractor {
    fn names(&self) -> &[String] {
        &self.names
    }

    fn feature_dim(&self) -> usize {
        self.dims.pointer
    }

    fn reset(&mut self) {
        self.reset_state();
    }

    fn extract(&mut self, frame: &Frame) -> Result<ObjectFrame, ExtractError> {
        Ok(self.step(frame)?)
    }

    fn describe(&self) -> String {
        self.describe.clone()
    }

    fn take_timings(&mut self) -> Vec<(String, std::time::Duration, u64)> {
        [
            &mut self.encode_image,
            &mut self.memory_attention,
            &mut self.decode,
            &mut self.encode_memory,
            &mut self.prompt_graph,
        ]
        .into_iter()
        .map(Graph::take_timing)
        .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bf16_rounds_to_nearest_even() {
        assert_eq!(round_bf16(1.0), 1.0);
        // 1 + 2^-8 lies halfway between 1 and 1 + 2^-7: ties go to the even mantissa, 1.
        assert_eq!(round_bf16(1.0 + 2f32.powi(-8)), 1.0);
        assert_eq!(round_bf16(1.0 + 3.0 * 2f32.powi(-8)), 1.0 + 2f32.powi(-6));
        assert_eq!(round_bf16(-0.1), -0.100097656);
        assert!(round_bf16(f32::NAN).is_nan());
    }

    #[test]
    fn antialiased_quarter_weights_are_the_triangle_filter() {
        // Downsampling x4: 8 taps with weights (1, 3, 5, 7, 7, 5, 3, 1) / 32 inside; at the
        // border the taps outside are dropped and the rest renormalised.
        let taps = antialias_taps(4, 16);
        assert_eq!(taps[1].0, 2);
        let inner: Vec<f32> = taps[1].1.iter().map(|w| w * 32.0).collect();
        assert_eq!(inner, [1.0, 3.0, 5.0, 7.0, 7.0, 5.0, 3.0, 1.0]);
        let border: Vec<f32> = taps[0].1.iter().map(|w| w * 28.0).collect();
        assert_eq!(taps[0].0, 0);
        for (got, want) in border.iter().zip([5.0, 7.0, 7.0, 5.0, 3.0, 1.0]) {
            assert!((got - want).abs() < 1e-5, "{border:?}");
        }
    }

    #[test]
    fn the_prompt_round_trip_keeps_a_block_and_drops_a_speck() {
        let s = 32;
        let mut masks = vec![0.0f32; 2 * s * s];
        for y in 8..24 {
            for x in 8..24 {
                masks[y * s + x] = 1.0;
            }
        }
        masks[s * s + 16 * s + 16] = 1.0; // one pixel: -10 wins every average around it
        let out = prompt_memory_masks(&masks, 2, s);
        assert_eq!(out[16 * s + 16], 1.0);
        assert_eq!(out[2 * s + 2], 0.0);
        assert!(out[s * s..].iter().all(|&v| v == 0.0));
    }
}
