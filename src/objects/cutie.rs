//! Cutie as ONNX graphs, with its inference state in the host, as Cutie's `InferenceCore` runs
//! it under OC-STORM (the contract and the step are in `models/README.md`, section "Cutie").
//!
//! The annotation frames become the permanent memory once, when the extractor is built. The
//! first episode continues from the prompt, as OC-STORM's does (it clears the memory only when
//! an episode ends, so its first episode's frame counter runs on from the annotation frames);
//! every later episode starts with an empty working memory and restarted counters
//! (`objects.onnx.cutie_reset_after_prompt` restarts them before the first episode too). A
//! frame is memorised every `mem_every` steps into a FIFO of `max_working_frames`; the top-k readout (inside the `readout` graph)
//! reads permanent and working memory together. The object feature is the object
//! transformer's first `feature_queries` queries after its last block, zero when the object wins
//! no pixel of the attention-guidance mask.
//!
//! Where upstream and OC-STORM differ from this host: OC-STORM runs Cutie under fp16 autocast;
//! this host runs whatever precision the export has (fp32 unless exported otherwise).
//!
//! State lives in `ort` tensors between frames: the memory bank and the object-memory sums are
//! built and bound to `readout` only when a frame joins or leaves the memory; sensory and the
//! image features go from graph to graph without passing through host vectors (on CUDA, without
//! leaving the GPU).

use super::annotation::AnnotationSet;
use super::extractor::{ExtractError, ObjectExtractor, ObjectFrame};
use super::onnx::{self, Backend, Dim, Graph, Manifest, OnnxError, Place, Preprocess, f32_port};
use crate::config::OnnxSection;
use crate::env::Frame;
use ort::value::Tensor;
use serde::Deserialize;
use std::collections::VecDeque;
use std::path::Path;

/// `dims` of a Cutie manifest.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CutieDims {
    pub key: usize,
    pub value: usize,
    pub sensory: usize,
    pub pixel: usize,
    pub embed: usize,
    pub queries: usize,
    pub feature_queries: usize,
    pub ms: [usize; 3],
    pub stride: usize,
}

/// `inference` of a Cutie manifest: the host's memory schedule.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CutieInference {
    pub mem_every: usize,
    pub max_working_frames: usize,
    pub stagger_updates: usize,
    pub top_k: usize,
}

/// One memorised frame, on the host (the bank is concatenated there): `key [Ck, hw]`,
/// `shrinkage [hw]`, `value [K, Cv, hw]` (a [`Place::Host`] output, kept as it came).
#[derive(Debug)]
struct MemoryFrame {
    key: Vec<f32>,
    shrinkage: Vec<f32>,
    value: Tensor<f32>,
}

/// `encode_image`'s outputs, left where the graph put them.
struct ImageFeatures {
    f8: Tensor<f32>,
    f4: Tensor<f32>,
    pix_feat: Tensor<f32>,
    key: Tensor<f32>,
    shrinkage: Tensor<f32>,
    selection: Tensor<f32>,
}

pub struct CutieExtractor {
    names: Vec<String>,
    dims: CutieDims,
    inference: CutieInference,
    feature_dim: usize,
    prep: Preprocess,
    /// `(h, w)` at stride 16.
    grid: (usize, usize),
    encode_image: Graph,
    encode_mask: Graph,
    readout: Graph,
    decode: Graph,
    permanent: Vec<MemoryFrame>,
    working: VecDeque<MemoryFrame>,
    /// The bound bank (`mem_key`, `mem_shrinkage`, `mem_value`, `obj_memory`) no longer matches
    /// the memory: rebuild and rebind it before the next readout.
    bank_stale: bool,
    /// How often the bank was rebuilt, for tests.
    bank_rebuilds: usize,
    /// `[K, Q, C + 1]` running sums.
    obj_memory: Vec<f32>,
    /// `[K, Cs, h, w]`.
    sensory: Tensor<f32>,
    /// `[K, H, W]` object probabilities of the previous frame.
    last_mask: Tensor<f32>,
    t: i64,
    last_mem_t: i64,
    stagger: Vec<i64>,
    /// No frame tracked since the prompt: a reset now is the first episode's start, which
    /// OC-STORM never clears (see the module comment).
    fresh: bool,
    describe: String,
}

impl std::fmt::Debug for CutieExtractor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.describe)
    }
}

/// The decoder-sensory update offsets (Cutie's `stagger_ti`).
fn stagger_set(mem_every: usize, stagger_updates: usize) -> Vec<i64> {
    if stagger_updates >= mem_every {
        (1..=mem_every as i64).collect()
    } else if stagger_updates == 1 {
        vec![1]
    } else {
        (0..stagger_updates)
            .map(|i| {
                let x = 1.0 + (mem_every as f64 - 1.0) * i as f64 / (stagger_updates - 1) as f64;
                x.round_ties_even() as i64
            })
            .collect()
    }
}

/// Cutie's `aggregate` then softmax: object probabilities `[K, n]` (any layout) with the
/// background prepended, as per-class logits `[K + 1, n]`.
fn aggregate_logits(probs: &[f32], k: usize, n: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; (k + 1) * n];
    let logit = |q: f32| {
        let q = q.clamp(1e-7, 1.0 - 1e-7);
        (q / (1.0 - q)).ln()
    };
    for i in 0..n {
        let mut bg = 1.0f32;
        for o in 0..k {
            bg *= 1.0 - probs[o * n + i];
        }
        out[i] = logit(bg);
        for o in 0..k {
            out[(o + 1) * n + i] = logit(probs[o * n + i]);
        }
    }
    out
}

/// Softmax over the class axis of `[C, n]`, in place.
fn softmax_classes(x: &mut [f32], c: usize, n: usize) {
    for i in 0..n {
        let max = (0..c)
            .map(|j| x[j * n + i])
            .fold(f32::NEG_INFINITY, f32::max);
        let mut sum = 0.0f32;
        for j in 0..c {
            let e = (x[j * n + i] - max).exp();
            x[j * n + i] = e;
            sum += e;
        }
        for j in 0..c {
            x[j * n + i] /= sum;
        }
    }
}

/// Cutie's four graphs, loaded and checked against the manifest's sizes.
struct CutieGraphs {
    encode_image: Graph,
    encode_mask: Graph,
    readout: Graph,
    decode: Graph,
}

impl CutieGraphs {
    /// Loads the graphs for `k` objects at the manifest's resolution.
    fn load(
        backend: &mut Backend,
        section: &OnnxSection,
        manifest: &Manifest,
        model_dir: &Path,
        dims: &CutieDims,
        k: usize,
    ) -> Result<Self, OnnxError> {
        let [rh, rw] = manifest.resolution;
        let (h, w) = (rh / dims.stride, rw / dims.stride);
        let (ck, cv, cs, cp, c, q) = (
            dims.key,
            dims.value,
            dims.sensory,
            dims.pixel,
            dims.embed,
            dims.queries,
        );
        let [c16, c8, c4] = dims.ms;
        use Dim::{Any, Is};
        let img = f32_port("image", &[Is(1), Is(3), Is(rh), Is(rw)]);
        let pix = f32_port("pix_feat", &[Is(1), Is(cp), Is(h), Is(w)]);
        let sens = f32_port("sensory", &[Is(k), Is(cs), Is(h), Is(w)]);
        let sens_out = f32_port("sensory_out", &[Is(k), Is(cs), Is(h), Is(w)]);
        let f8 = f32_port("f8", &[Is(1), Is(c8), Is(2 * h), Is(2 * w)]);
        let f4 = f32_port("f4", &[Is(1), Is(c4), Is(4 * h), Is(4 * w)]);
        let key = f32_port("key", &[Is(1), Is(ck), Is(h), Is(w)]);
        let sel = f32_port("selection", &[Is(1), Is(ck), Is(h), Is(w)]);
        let readout_port = f32_port("readout", &[Is(k), Is(c), Is(h), Is(w)]);
        let mut load = |name, inputs: &[onnx::Port], outputs: &[onnx::Port]| {
            Graph::load(backend, section, manifest, model_dir, name, inputs, outputs)
        };
        let encode_image = load(
            "encode_image",
            std::slice::from_ref(&img),
            &[
                f32_port("f16", &[Is(1), Is(c16), Is(h), Is(w)]),
                f8.clone(),
                f4.clone(),
                pix.clone(),
                key.clone(),
                f32_port("shrinkage", &[Is(1), Is(1), Is(h), Is(w)]),
                sel.clone(),
            ],
        )?;
        let encode_mask = load(
            "encode_mask",
            &[
                img.clone(),
                pix.clone(),
                sens.clone(),
                f32_port("masks", &[Is(k), Is(rh), Is(rw)]),
            ],
            &[
                f32_port("value", &[Is(k), Is(cv), Is(h), Is(w)]),
                sens_out.clone(),
                f32_port("summary", &[Is(k), Is(q), Is(c + 1)]),
            ],
        )?;
        let readout = load(
            "readout",
            &[
                key,
                sel,
                f32_port("mem_key", &[Is(ck), Any]),
                f32_port("mem_shrinkage", &[Is(1), Any]),
                f32_port("mem_value", &[Is(k), Is(cv), Any]),
                pix,
                sens.clone(),
                f32_port("last_mask", &[Is(k), Is(rh), Is(rw)]),
                f32_port("obj_memory", &[Is(k), Is(q), Is(c + 1)]),
            ],
            &[
                readout_port.clone(),
                f32_port("query", &[Is(k), Is(q), Is(c)]),
                f32_port("fg_pixels", &[Is(k)]),
            ],
        )?;
        let decode = load(
            "decode",
            &[f8, f4, readout_port, sens],
            &[f32_port("logits", &[Is(k), Is(4 * h), Is(4 * w)]), sens_out],
        )?;
        Ok(Self {
            encode_image,
            encode_mask,
            readout,
            decode,
        })
    }
}

/// Checks the manifest's sizes and schedule against what the host needs.
fn check_manifest(
    manifest: &Manifest,
    dims: &CutieDims,
    inference: &CutieInference,
    model_dir: &Path,
) -> Result<(), OnnxError> {
    let mpath = model_dir.join("manifest.json");
    let bad = |message: String| OnnxError::Manifest {
        path: mpath.clone(),
        message,
    };
    let [rh, rw] = manifest.resolution;
    if dims.stride == 0 || rh % dims.stride != 0 || rw % dims.stride != 0 {
        return Err(bad(format!(
            "resolution {rh}x{rw} is not a multiple of the stride {}",
            dims.stride
        )));
    }
    if dims.feature_queries * dims.embed != manifest.feature_dim
        || dims.feature_queries > dims.queries
    {
        return Err(bad(format!(
            "feature_dim {} is not dims.feature_queries {} x dims.embed {} (with feature_queries <= queries {})",
            manifest.feature_dim, dims.feature_queries, dims.embed, dims.queries
        )));
    }
    if inference.mem_every == 0 {
        return Err(bad("inference.mem_every must be at least 1".into()));
    }
    Ok(())
}

impl CutieExtractor {
    pub fn new(
        set: &AnnotationSet,
        model_dir: &Path,
        section: &OnnxSection,
    ) -> Result<Self, OnnxError> {
        let manifest = Manifest::load(model_dir, "cutie")?;
        let dims: CutieDims = manifest.block(model_dir, "dims")?;
        let inference: CutieInference = manifest.block(model_dir, "inference")?;
        check_manifest(&manifest, &dims, &inference, model_dir)?;
        let [rh, rw] = manifest.resolution;
        let k = set.names().len();
        let mut backend = Backend::new(section)?;
        let (h, w) = (rh / dims.stride, rw / dims.stride);
        let (cs, c, q) = (dims.sensory, dims.embed, dims.queries);
        let graphs = CutieGraphs::load(&mut backend, section, &manifest, model_dir, &dims, k)?;
        let describe = format!(
            "cutie ({}, {} objects, {}x{} input, {} annotation frames, mem every {}, {} working frames, {}, {})",
            model_dir.display(),
            k,
            rh,
            rw,
            set.frames.len(),
            inference.mem_every,
            inference.max_working_frames,
            if section.cutie_reset_after_prompt {
                "counters reset after the prompt"
            } else {
                "first episode continues the prompt"
            },
            backend.describe()
        );
        let mut me = Self {
            names: set.names().to_vec(),
            dims,
            inference,
            feature_dim: manifest.feature_dim,
            prep: Preprocess::new(&manifest),
            grid: (h, w),
            encode_image: graphs.encode_image,
            encode_mask: graphs.encode_mask,
            readout: graphs.readout,
            decode: graphs.decode,
            permanent: Vec::new(),
            working: VecDeque::new(),
            bank_stale: true,
            bank_rebuilds: 0,
            obj_memory: vec![0.0; k * q * (c + 1)],
            sensory: onnx::tensor(&[k, cs, h, w], vec![0.0; k * cs * h * w])?,
            last_mask: onnx::tensor(&[k, rh, rw], vec![0.0; k * rh * rw])?,
            t: -1,
            last_mem_t: 0,
            stagger: stagger_set(inference.mem_every, inference.stagger_updates),
            fresh: true,
            describe,
        };
        for a in &set.frames {
            me.prompt(&a.frame, &a.mask)?;
        }
        if section.cutie_reset_after_prompt {
            me.reset_state();
        }
        Ok(me)
    }

    fn k(&self) -> usize {
        self.names.len()
    }

    fn hw(&self) -> usize {
        self.grid.0 * self.grid.1
    }

    /// How often the memory bank was rebuilt and rebound to `readout`: once for the annotation
    /// frames, then once after every frame that joins the working memory and after every reset
    /// that empties it, never on the frames between.
    pub fn bank_rebuilds(&self) -> usize {
        self.bank_rebuilds
    }

    /// # Shapes
    /// - `image`: `[1, 3, H, W]`
    fn encode(&mut self, image: &Tensor<f32>) -> Result<ImageFeatures, OnnxError> {
        let (h, w) = self.grid;
        let (ck, cp) = (self.dims.key, self.dims.pixel);
        let [_, c8, c4] = self.dims.ms;
        let g = &mut self.encode_image;
        g.bind("image", image)?;
        let out = g.run(&[
            ("f8", &[1, c8, 2 * h, 2 * w], Place::Device),
            ("f4", &[1, c4, 4 * h, 4 * w], Place::Device),
            ("pix_feat", &[1, cp, h, w], Place::Device),
            ("key", &[1, ck, h, w], Place::Device),
            ("shrinkage", &[1, 1, h, w], Place::Device),
            ("selection", &[1, ck, h, w], Place::Device),
        ])?;
        let [f8, f4, pix_feat, key, shrinkage, selection]: [Tensor<f32>; 6] =
            out.try_into().expect("six outputs asked for");
        Ok(ImageFeatures {
            f8,
            f4,
            pix_feat,
            key,
            shrinkage,
            selection,
        })
    }

    /// Runs the mask encoder on `self.last_mask`; returns the memory frame and updates sensory
    /// and the object memory.
    fn memorise(
        &mut self,
        image: &Tensor<f32>,
        feats: &ImageFeatures,
    ) -> Result<MemoryFrame, OnnxError> {
        let (h, w) = self.grid;
        let k = self.k();
        let d = self.dims;
        let g = &mut self.encode_mask;
        g.bind("image", image)?;
        g.bind("pix_feat", &feats.pix_feat)?;
        g.bind("sensory", &self.sensory)?;
        g.bind("masks", &self.last_mask)?;
        let out = g.run(&[
            ("value", &[k, d.value, h, w], Place::Host),
            ("sensory_out", &[k, d.sensory, h, w], Place::Device),
            ("summary", &[k, d.queries, d.embed + 1], Place::Host),
        ])?;
        let [value, sensory, summary]: [Tensor<f32>; 3] =
            out.try_into().expect("three outputs asked for");
        self.sensory = sensory;
        for (m, s) in self.obj_memory.iter_mut().zip(onnx::host(&summary)?.iter()) {
            *m += s;
        }
        self.bank_stale = true;
        Ok(MemoryFrame {
            key: onnx::host(&feats.key)?.into_owned(),
            shrinkage: onnx::host(&feats.shrinkage)?.into_owned(),
            value,
        })
    }

    /// One annotation frame: a permanent memory frame with a given mask.
    fn prompt(&mut self, frame: &Frame, mask: &super::annotation::Mask) -> Result<(), OnnxError> {
        self.t += 1;
        let k = self.k();
        let [rh, rw] = self.prep.resolution;
        let image = onnx::tensor(&[1, 3, rh, rw], self.prep.image(frame))?;
        let feats = self.encode(&image)?;
        let n = rh * rw;
        let onehot = self.prep.masks(mask, k);
        let mut probs = aggregate_logits(&onehot, k, n);
        softmax_classes(&mut probs, k + 1, n);
        probs.drain(..n);
        self.last_mask = onnx::tensor(&[k, rh, rw], probs)?;
        let mem = self.memorise(&image, &feats)?;
        self.permanent.push(mem);
        self.last_mem_t = self.t;
        Ok(())
    }

    fn reset_state(&mut self) {
        self.t = -1;
        self.last_mem_t = 0;
        if !self.working.is_empty() {
            self.working.clear();
            self.bank_stale = true;
        }
    }

    /// Concatenates permanent and working memory along the token axis and binds the result, with
    /// the object-memory sums, to `readout`, where it stays until the memory changes again.
    fn rebuild_bank(&mut self) -> Result<(), OnnxError> {
        let hw = self.hw();
        let (ck, cv, k) = (self.dims.key, self.dims.value, self.k());
        let frames: Vec<&MemoryFrame> = self.permanent.iter().chain(&self.working).collect();
        let n = frames.len() * hw;
        let mut key = vec![0.0f32; ck * n];
        let mut shrinkage = Vec::with_capacity(n);
        let mut value = vec![0.0f32; k * cv * n];
        for (fi, f) in frames.iter().enumerate() {
            for c in 0..ck {
                key[c * n + fi * hw..c * n + (fi + 1) * hw]
                    .copy_from_slice(&f.key[c * hw..(c + 1) * hw]);
            }
            shrinkage.extend_from_slice(&f.shrinkage);
            let fv = onnx::host(&f.value)?;
            for row in 0..k * cv {
                value[row * n + fi * hw..row * n + (fi + 1) * hw]
                    .copy_from_slice(&fv[row * hw..(row + 1) * hw]);
            }
        }
        let d = self.dims;
        let obj_memory = onnx::tensor(&[k, d.queries, d.embed + 1], self.obj_memory.clone())?;
        let g = &mut self.readout;
        g.bind("mem_key", &onnx::tensor(&[ck, n], key)?)?;
        g.bind("mem_shrinkage", &onnx::tensor(&[1, n], shrinkage)?)?;
        g.bind("mem_value", &onnx::tensor(&[k, cv, n], value)?)?;
        g.bind("obj_memory", &obj_memory)?;
        self.bank_stale = false;
        self.bank_rebuilds += 1;
        Ok(())
    }

    /// Object probabilities `[K + 1, H, W]` from the decoder's stride-4 logits.
    fn probabilities(&self, logits: &[f32]) -> Vec<f32> {
        let k = self.k();
        let [rh, rw] = self.prep.resolution;
        let (lh, lw) = (4 * self.grid.0, 4 * self.grid.1);
        let small = lh * lw;
        let p: Vec<f32> = logits.iter().map(|&x| onnx::sigmoid(x)).collect();
        let agg = aggregate_logits(&p, k, small);
        let n = rh * rw;
        let mut up = vec![0.0f32; (k + 1) * n];
        for c in 0..=k {
            onnx::bilinear(
                &agg[c * small..(c + 1) * small],
                lh,
                lw,
                rh,
                rw,
                &mut up[c * n..(c + 1) * n],
            );
        }
        softmax_classes(&mut up, k + 1, n);
        up
    }

    fn step(&mut self, frame: &Frame) -> Result<ObjectFrame, OnnxError> {
        self.fresh = false;
        self.t += 1;
        let d = self.t - self.last_mem_t;
        let k = self.k();
        let dims = self.dims;
        let (h, w) = self.grid;
        let [rh, rw] = self.prep.resolution;
        let image = onnx::tensor(&[1, 3, rh, rw], self.prep.image(frame))?;
        let feats = self.encode(&image)?;
        if self.bank_stale {
            self.rebuild_bank()?;
        }
        // The bank and object memory are bound already; only this frame's tensors are bound here.
        let g = &mut self.readout;
        g.bind("key", &feats.key)?;
        g.bind("selection", &feats.selection)?;
        g.bind("pix_feat", &feats.pix_feat)?;
        g.bind("sensory", &self.sensory)?;
        g.bind("last_mask", &self.last_mask)?;
        let out = g.run(&[
            ("readout", &[k, dims.embed, h, w], Place::Device),
            ("query", &[k, dims.queries, dims.embed], Place::Host),
            ("fg_pixels", &[k], Place::Host),
        ])?;
        let [readout, query, fg]: [Tensor<f32>; 3] = out.try_into().expect("three outputs");

        let g = &mut self.decode;
        g.bind("f8", &feats.f8)?;
        g.bind("f4", &feats.f4)?;
        g.bind("readout", &readout)?;
        g.bind("sensory", &self.sensory)?;
        let out = g.run(&[
            ("logits", &[k, 4 * h, 4 * w], Place::Host),
            ("sensory_out", &[k, dims.sensory, h, w], Place::Device),
        ])?;
        let [logits, sensory]: [Tensor<f32>; 2] = out.try_into().expect("two outputs");
        if self.stagger.contains(&d) {
            self.sensory = sensory;
        }
        let probs = self.probabilities(&onnx::host(&logits)?);
        let px = rh * rw;
        self.last_mask = onnx::tensor(&[k, rh, rw], probs[px..].to_vec())?;
        if d >= self.inference.mem_every as i64 {
            let mem = self.memorise(&image, &feats)?;
            self.working.push_back(mem);
            while self.working.len() > self.inference.max_working_frames {
                self.working.pop_front();
            }
            self.last_mem_t = self.t;
        }

        let mut objs = ObjectFrame::new(k, self.feature_dim);
        let per = dims.queries * dims.embed;
        let (query, fg) = (onnx::host(&query)?, onnx::host(&fg)?);
        for o in 0..k {
            if fg[o] > 0.0 {
                objs.present[o] = true;
                objs.features[o * self.feature_dim..(o + 1) * self.feature_dim]
                    .copy_from_slice(&query[o * per..o * per + self.feature_dim]);
            }
        }
        let mask = self.prep.id_mask(&probs, k + 1, frame.width, frame.height);
        objs.set_mask(mask);
        Ok(objs)
    }
}

impl ObjectExtractor for CutieExtractor {
    fn names(&self) -> &[String] {
        &self.names
    }

    fn feature_dim(&self) -> usize {
        self.feature_dim
    }

    fn reset(&mut self) {
        // Callers reset at every episode start, the first included; OC-STORM resets at every
        // episode end, so the first start is no reset there.
        if !self.fresh {
            self.reset_state();
        }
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
            &mut self.readout,
            &mut self.decode,
            &mut self.encode_mask,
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
    fn stagger_set_is_every_offset_up_to_mem_every_by_default() {
        assert_eq!(stagger_set(5, 5), vec![1, 2, 3, 4, 5]);
        assert_eq!(stagger_set(5, 9), vec![1, 2, 3, 4, 5]);
        // numpy's round(linspace(1, 5, 3)) = [1, 3, 5].
        assert_eq!(stagger_set(5, 3), vec![1, 3, 5]);
    }

    #[test]
    fn aggregate_of_a_one_hot_mask_keeps_it_nearly_one_hot() {
        // Two objects, three pixels: object 1, object 2, background.
        let onehot = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0];
        let mut p = aggregate_logits(&onehot, 2, 3);
        softmax_classes(&mut p, 3, 3);
        // Background row, then the objects.
        assert!(p[2] > 0.99 && p[3] > 0.99 && p[7] > 0.99);
        assert!(p[0] < 1e-6 && p[4] < 1e-6);
    }
}
