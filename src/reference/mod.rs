//! The reference implementation's weights in octorm.
//!
//! The reference is the code that produced the paper's scores, weipu-zhang/OC-STORM (at
//! 90a6c28). [`names`] maps each of octorm's parameters to the reference's state-dict names;
//! [`ReferenceTensors`] reads a safetensors file of them (`scripts/reference/pth_to_safetensors.py`
//! writes one from a checkpoint saved with `torch.save`); [`load_world_model`] and [`load_agent`]
//! put them into octorm's modules, refusing a missing, extra or misshapen tensor with both names.
//! `octorm import-reference` writes an octorm checkpoint from them, and `tests/parity.rs` loads
//! the reference's recorded weights this way before comparing every number it computed.

pub mod import;
pub mod names;

use crate::agent::{ActorCritic, AgentConfig};
use crate::model::{WorldModel, WorldModelConfig};
use burn::store::burn_pack::{Bytes, DType, Tensor as PackTensor};
use burn::store::{ModuleSnapshot, ModuleStore, SafetensorsStore};
use names::Source;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// Why reference weights could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum ImportError {
    #[error("cannot read {path}: {why}")]
    Read { path: PathBuf, why: String },
    #[error("the reference has no model like this one: {0}")]
    Unsupported(String),
    #[error("the reference's {reference} (for octorm's {octorm}) is missing")]
    Missing { octorm: String, reference: String },
    #[error(
        "the reference's {reference} has shape {found:?} where octorm's {octorm} needs {needs:?} (the config's sizes differ from the reference model's)"
    )]
    Shape {
        octorm: String,
        reference: String,
        found: Vec<usize>,
        needs: Vec<usize>,
    },
    #[error(
        "{} tensor(s) under {prefix} that octorm's model has no place for (another model, or the config's sizes differ): {}",
        names.len(),
        names.join(", ")
    )]
    Extra { prefix: String, names: Vec<String> },
    #[error("octorm's {0} has no entry in the name map (a defect of octorm's map)")]
    Unmapped(String),
    #[error("the model refused the converted weights: {0}")]
    Apply(String),
}

/// Float tensors by name: `[shape], values` (row-major).
#[derive(Debug, Clone, Default)]
pub struct ReferenceTensors {
    pub tensors: BTreeMap<String, (Vec<usize>, Vec<f32>)>,
}

impl ReferenceTensors {
    /// Every float tensor of a safetensors file (f32, f16, bf16 or f64, read as f32). Integer
    /// tensors (batch norm's `num_batches_tracked`) are left out.
    pub fn read(path: &Path) -> Result<Self, ImportError> {
        let err = |why: String| ImportError::Read {
            path: path.to_path_buf(),
            why,
        };
        if !path.is_file() {
            return Err(err("no such file".into()));
        }
        let mut store = SafetensorsStore::from_file(path);
        let all = store.get_all_tensors().map_err(|e| err(e.to_string()))?;
        let mut tensors = BTreeMap::new();
        for (name, t) in all {
            let bytes = t.to_bytes().map_err(|e| err(e.to_string()))?;
            let values: Vec<f32> = match t.dtype {
                DType::F32 => bytes
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect(),
                DType::F64 => bytes
                    .chunks_exact(8)
                    .map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")) as f32)
                    .collect(),
                DType::F16 => bytes
                    .chunks_exact(2)
                    .map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32())
                    .collect(),
                DType::BF16 => bytes
                    .chunks_exact(2)
                    .map(|b| half::bf16::from_le_bytes([b[0], b[1]]).to_f32())
                    .collect(),
                _ => continue,
            };
            tensors.insert(name.clone(), (t.shape.to_vec(), values));
        }
        Ok(Self { tensors })
    }

    /// The tensors under `prefix/`, with the prefix taken off (a golden file keeps the
    /// reference's weights under `param/`).
    pub fn under(&self, prefix: &str) -> Self {
        let p = format!("{prefix}/");
        Self {
            tensors: self
                .tensors
                .iter()
                .filter_map(|(n, t)| n.strip_prefix(&p).map(|n| (n.to_string(), t.clone())))
                .collect(),
        }
    }

    fn get(&self, name: &str, octorm: &str) -> Result<&(Vec<usize>, Vec<f32>), ImportError> {
        self.tensors.get(name).ok_or_else(|| ImportError::Missing {
            octorm: octorm.into(),
            reference: name.into(),
        })
    }
}

/// `[rows, cols]` -> `[cols, rows]`.
fn transpose(shape: &[usize], v: &[f32]) -> (Vec<usize>, Vec<f32>) {
    let (r, c) = (shape[0], shape[1]);
    let mut out = vec![0f32; v.len()];
    for i in 0..r {
        for j in 0..c {
            out[j * r + i] = v[i * c + j];
        }
    }
    (vec![c, r], out)
}

fn shape_error(octorm: &str, reference: &str, found: &[usize], needs: &[usize]) -> ImportError {
    ImportError::Shape {
        octorm: octorm.into(),
        reference: reference.into(),
        found: found.to_vec(),
        needs: needs.to_vec(),
    }
}

/// The octorm tensor `octorm` of shape `needs` from the reference's tensors.
fn convert(
    octorm: &str,
    needs: &[usize],
    source: &Source,
    src: &ReferenceTensors,
) -> Result<Vec<f32>, ImportError> {
    let matrix = |name: &str| -> Result<(Vec<usize>, Vec<f32>), ImportError> {
        let (shape, v) = src.get(name, octorm)?;
        if shape.len() != 2 {
            return Err(shape_error(octorm, name, shape, &[needs[1], needs[0]]));
        }
        Ok(transpose(shape, v))
    };
    let (shape, values, reference) = match source {
        Source::Same(name) => {
            let (shape, v) = src.get(name, octorm)?;
            (shape.clone(), v.clone(), name.clone())
        }
        Source::Transposed(name) => {
            let (shape, v) = matrix(name)?;
            (shape, v, name.clone())
        }
        Source::Qkv(names) => {
            // [d, d] each, transposed; octorm's columns are q, then k, then v.
            let parts = names
                .iter()
                .map(|n| matrix(n))
                .collect::<Result<Vec<_>, _>>()?;
            let rows = parts[0].0[0];
            for (p, n) in parts.iter().zip(names) {
                if p.0[0] != rows || needs.len() != 2 || p.0[1] * 3 != needs[1] {
                    return Err(shape_error(
                        octorm,
                        n,
                        &[p.0[1], p.0[0]],
                        &[needs.get(1).map_or(0, |c| c / 3), needs[0]],
                    ));
                }
            }
            let cols = parts[0].0[1];
            let mut v = Vec::with_capacity(rows * cols * 3);
            for i in 0..rows {
                for p in &parts {
                    v.extend_from_slice(&p.1[i * cols..(i + 1) * cols]);
                }
            }
            (vec![rows, 3 * cols], v, names[0].clone())
        }
        Source::TransposedRows(name, order) => {
            let (shape, v) = matrix(name)?;
            if shape[0] != order.len() {
                return Err(shape_error(
                    octorm,
                    name,
                    &[shape[1], shape[0]],
                    &[needs[1], needs[0]],
                ));
            }
            let cols = shape[1];
            let mut out = Vec::with_capacity(v.len());
            for &from in order {
                out.extend_from_slice(&v[from * cols..(from + 1) * cols]);
            }
            (shape, out, name.clone())
        }
    };
    if shape != needs {
        // Both shapes as the reference stores them (a Linear's weight `[out, in]`).
        let (found, needs) = match source {
            Source::Same(_) => (shape, needs.to_vec()),
            Source::Qkv(_) => (
                shape.iter().rev().copied().collect(),
                vec![needs[1] / 3, needs[0]],
            ),
            _ => (
                shape.iter().rev().copied().collect(),
                needs.iter().rev().copied().collect(),
            ),
        };
        return Err(shape_error(octorm, &reference, &found, &needs));
    }
    Ok(values)
}

/// Octorm-named tensors made through `map` from the reference's, for every tensor of `module`
/// (shapes checked against it); every reference tensor under `prefix.` must be used.
fn convert_mapped<M: ModuleSnapshot>(
    module: &M,
    map: Vec<(String, Source)>,
    src: &ReferenceTensors,
    prefix: &str,
) -> Result<Vec<(PackTensor, Vec<f32>)>, ImportError> {
    let map: BTreeMap<String, Source> = map.into_iter().collect();
    let mut used = BTreeSet::new();
    let mut out = Vec::new();
    for t in module.collect(None, None, false) {
        let source = map
            .get(&t.name)
            .ok_or_else(|| ImportError::Unmapped(t.name.clone()))?;
        let values = convert(&t.name, &t.shape.to_vec(), source, src)?;
        used.extend(source.inputs().into_iter().map(String::from));
        out.push((t, values));
    }
    let extra: Vec<String> = src
        .tensors
        .keys()
        .filter(|n| n.starts_with(&format!("{prefix}.")) && !used.contains(*n))
        .cloned()
        .collect();
    if !extra.is_empty() {
        return Err(ImportError::Extra {
            prefix: format!("{prefix}."),
            names: extra,
        });
    }
    Ok(out)
}

/// Puts the converted tensors into `module`.
fn apply<M: ModuleSnapshot>(
    module: &mut M,
    converted: Vec<(PackTensor, Vec<f32>)>,
) -> Result<(), ImportError> {
    let tensors = converted
        .into_iter()
        .map(|(t, values)| {
            let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
            PackTensor::new(
                t.name,
                DType::F32,
                t.shape,
                t.param_id,
                Bytes::from_bytes_vec(bytes),
            )
        })
        .collect();
    let result = module.apply(tensors, None, None, false);
    match crate::train::checkpoint::apply_mismatch(&result) {
        Some(why) => Err(ImportError::Apply(why)),
        None => Ok(()),
    }
}

/// Named tensors in octorm's layout: `(shape, values)` by octorm path.
pub type OctormTensors = BTreeMap<String, (Vec<usize>, Vec<f32>)>;

fn named(converted: Vec<(PackTensor, Vec<f32>)>) -> OctormTensors {
    converted
        .into_iter()
        .map(|(t, v)| (t.name, (t.shape.to_vec(), v)))
        .collect()
}

/// The reference's world-model tensors (`world_model.*`: weights, or their gradients) in
/// octorm's names and layouts, for `model`'s every tensor.
pub fn world_model_tensors(
    model: &WorldModel,
    src: &ReferenceTensors,
) -> Result<OctormTensors, ImportError> {
    let map = names::world_model_map(model.config()).map_err(ImportError::Unsupported)?;
    convert_mapped(model, map, src, "world_model").map(named)
}

/// The reference's actor-critic tensors (`actor_critic.*`) in octorm's names and layouts.
pub fn agent_tensors(
    nets: &ActorCritic,
    agent: &AgentConfig,
    wm: &WorldModelConfig,
    src: &ReferenceTensors,
) -> Result<OctormTensors, ImportError> {
    let map = names::agent_map(agent, wm).map_err(ImportError::Unsupported)?;
    convert_mapped(nets, map, src, "actor_critic").map(named)
}

/// A module's float tensors by path, `(shape, values)` (for comparisons).
pub fn module_tensors<M: ModuleSnapshot>(module: &M) -> OctormTensors {
    module
        .collect(None, None, false)
        .into_iter()
        .map(|t| {
            let bytes = t.to_bytes().expect("a module's tensor");
            let values = bytes
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            (t.name.clone(), (t.shape.to_vec(), values))
        })
        .collect()
}

/// Loads the reference's world-model tensors (`world_model.*`) into `model`.
pub fn load_world_model(model: &mut WorldModel, src: &ReferenceTensors) -> Result<(), ImportError> {
    let map = names::world_model_map(model.config()).map_err(ImportError::Unsupported)?;
    let converted = convert_mapped(model, map, src, "world_model")?;
    apply(model, converted)
}

/// Loads the reference's actor-critic tensors (`actor_critic.*`) into `nets`, which read the
/// features of a world model built from `wm`.
pub fn load_agent(
    nets: &mut ActorCritic,
    agent: &AgentConfig,
    wm: &WorldModelConfig,
    src: &ReferenceTensors,
) -> Result<(), ImportError> {
    let map = names::agent_map(agent, wm).map_err(ImportError::Unsupported)?;
    let converted = convert_mapped(nets, map, src, "actor_critic")?;
    apply(nets, converted)
}
