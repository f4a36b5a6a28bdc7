//! ONNX Runtime plumbing shared by the Cutie and SAM2 hosts: finding and loading the runtime
//! library, the export folder's `manifest.json`, loading graphs and checking them against the
//! contract in `models/README.md`, and the image operations both hosts do around the graphs.
//!
//! ONNX Runtime is loaded at run time (`ort`'s `load-dynamic`), never downloaded at build time:
//! the library comes from `objects.onnx.library`, `ORT_DYLIB_PATH`, the project's `.venv` (which
//! `scripts/test.sh` makes) or the `onnxruntime` wheel of `python3`.
//!
//! Every graph runs through an ONNX Runtime IO binding, on the CPU provider as on CUDA, so the
//! tests exercise the path a GPU takes. Inputs stay bound between calls: a host rebinds only what
//! changed (the memory bank only when a frame joins or leaves it), and on CUDA a bound host tensor
//! is copied to the GPU once, when it is bound. Outputs are `ort` tensors, placed where their
//! reader is: [`Place::Device`] for those that only feed another graph (on CUDA they never leave
//! the GPU), [`Place::Host`] for those the host reads.

use super::annotation::Mask;
use crate::config::{OnnxProvider, OnnxSection};
use crate::env::Frame;
use ort::environment::Environment;
use ort::ep::ExecutionProvider;
use ort::memory::{AllocationDevice, AllocatorType, MemoryInfo, MemoryType};
use ort::session::{IoBinding, Session, SessionOutputs};
use ort::value::{Tensor, TensorElementType, TensorValueType, Value, ValueType, ValueTypeMarker};
use serde::Deserialize;
use std::borrow::Cow;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// The manifest format this host reads.
pub const MANIFEST_FORMAT: u32 = 1;

#[derive(Debug, thiserror::Error)]
pub enum OnnxError {
    #[error(
        "no ONNX Runtime library found (tried: {tried}); install one with `python3 -m pip install onnxruntime==1.32.0` \
         (or run scripts/test.sh, which makes .venv), or point objects.onnx.library or ORT_DYLIB_PATH at libonnxruntime.so"
    )]
    NoRuntime { tried: String },
    #[error("cannot load the ONNX Runtime library {}: {message}", path.display())]
    Runtime { path: PathBuf, message: String },
    #[error(
        "ONNX Runtime is already loaded from {} in this process; cannot also load {}",
        loaded.display(), wanted.display()
    )]
    OtherRuntime { loaded: PathBuf, wanted: PathBuf },
    #[error("{}: {message}", path.display())]
    Manifest { path: PathBuf, message: String },
    #[error("{}: graph `{graph}` is missing (the manifest names it; see models/README.md)", path.display())]
    MissingGraph { path: PathBuf, graph: String },
    #[error("{}: cannot load the graph: {message}", path.display())]
    Graph { path: PathBuf, message: String },
    #[error("{}: {tensor}: the contract (models/README.md) expects {expected}, the graph has {found}", path.display())]
    Contract {
        path: PathBuf,
        tensor: String,
        expected: String,
        found: String,
    },
    #[error(
        "objects.onnx.provider = \"cuda\", but the ONNX Runtime library {} has no CUDA execution provider; \
         install the GPU build (`python3 -m pip install onnxruntime-gpu`, which needs CUDA and cuDNN) and point \
         objects.onnx.library or ORT_DYLIB_PATH at its libonnxruntime.so, or set objects.onnx.provider = \"auto\" or \"cpu\"",
        library.display()
    )]
    NoCuda { library: PathBuf },
    #[error(
        "{}: graph `{graph}` is marked fp16 (`precision`), which this host runs only on the CUDA provider, \
         and the graphs run on the CPU ({chosen}); use an fp32 export here",
        path.display()
    )]
    Fp16OnCpu {
        path: PathBuf,
        graph: String,
        chosen: String,
    },
    #[error("graph `{graph}` failed: {message}")]
    Run { graph: String, message: String },
    #[error("graph `{graph}` returned {tensor} of shape {found:?}; expected {expected:?}")]
    OutputShape {
        graph: String,
        tensor: String,
        expected: Vec<usize>,
        found: Vec<i64>,
    },
}

/// Where ONNX Runtime is looked for, in order; the first that exists is loaded.
pub fn library_candidates(section: &OnnxSection) -> Vec<PathBuf> {
    let mut out = Vec::new();
    if let Some(p) = &section.library {
        out.push(p.clone());
        // A configured path is the user's choice: do not silently load another one.
        return out;
    }
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH") {
        out.push(PathBuf::from(p));
        return out;
    }
    let venv = Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv");
    out.extend(wheel_libraries(&venv.join("lib")));
    if let Some(site) = python_onnxruntime_dir() {
        out.extend(libraries_in(&site.join("capi")));
    }
    out
}

/// `lib/python3.*/site-packages/onnxruntime/capi/libonnxruntime.so*` under a virtual environment.
fn wheel_libraries(lib: &Path) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(lib) else {
        return Vec::new();
    };
    let mut out = Vec::new();
    for e in entries.flatten() {
        let capi = e.path().join("site-packages/onnxruntime/capi");
        out.extend(libraries_in(&capi));
    }
    out.sort();
    out
}

fn libraries_in(dir: &Path) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut out: Vec<PathBuf> = entries
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("libonnxruntime.so") || n == "onnxruntime.dll")
        })
        .collect();
    out.sort();
    out
}

fn python_onnxruntime_dir() -> Option<PathBuf> {
    let out = std::process::Command::new("python3")
        .args([
            "-c",
            "import os, onnxruntime; print(os.path.dirname(onnxruntime.__file__))",
        ])
        .stderr(std::process::Stdio::null())
        .output()
        .ok()?;
    out.status
        .success()
        .then(|| PathBuf::from(String::from_utf8_lossy(&out.stdout).trim().to_string()))
}

static RUNTIME: OnceLock<Result<(PathBuf, Environment), String>> = OnceLock::new();

/// The process's ONNX Runtime environment and the library it was loaded from, loading the
/// library on first use.
pub fn environment(
    section: &OnnxSection,
) -> Result<(&'static Path, &'static Environment), OnnxError> {
    let candidates = library_candidates(section);
    let Some(path) = candidates.iter().find(|p| p.is_file()).cloned() else {
        let tried = if candidates.is_empty() {
            "objects.onnx.library, ORT_DYLIB_PATH, .venv, python3's onnxruntime".to_string()
        } else {
            candidates
                .iter()
                .map(|p| p.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        };
        return Err(OnnxError::NoRuntime { tried });
    };
    let loaded = RUNTIME.get_or_init(|| {
        let env = ort::init_from(&path)
            .map_err(|e| e.to_string())?
            .with_name("octorm")
            .build()
            .map_err(|e| e.to_string())?;
        Ok((path.clone(), env))
    });
    match loaded {
        Ok((at, env)) if *at == path => Ok((at.as_path(), env)),
        Ok((at, _)) => Err(OnnxError::OtherRuntime {
            loaded: at.clone(),
            wanted: path,
        }),
        Err(message) => Err(OnnxError::Runtime {
            path,
            message: message.clone(),
        }),
    }
}

/// The execution provider that runs an extractor's graphs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Provider {
    Cpu,
    Cuda,
}

/// The loaded runtime and the provider chosen for one extractor (`objects.onnx.provider`), which
/// every graph of the extractor is loaded with.
#[derive(Debug)]
pub struct Backend {
    env: &'static Environment,
    provider: Provider,
    /// For `"auto"`: why the provider was chosen; `None` when the config named it.
    auto: Option<String>,
}

impl Backend {
    /// Loads the runtime library and resolves `objects.onnx.provider`: `"auto"` takes CUDA when
    /// the library has its provider, `"cuda"` without it is an error rather than a silent CPU run.
    pub fn new(section: &OnnxSection) -> Result<Self, OnnxError> {
        let (library, env) = environment(section)?;
        // Whether the library was built with the provider, not whether a GPU answers; a failure
        // of the latter shows when the first graph is loaded.
        let cuda = ort::ep::CUDA::is_available().map_err(|e| OnnxError::Runtime {
            path: library.to_path_buf(),
            message: format!("cannot list its execution providers: {e}"),
        })?;
        let (provider, auto) = choose_provider(section.provider, cuda, section.gpu_device)
            .ok_or_else(|| OnnxError::NoCuda {
                library: library.to_path_buf(),
            })?;
        Ok(Self {
            env,
            provider,
            auto,
        })
    }

    /// The provider and how it was chosen, for an extractor's `describe()` line:
    /// `provider cpu (auto: ...)`.
    pub fn describe(&self) -> String {
        let name = match self.provider {
            Provider::Cpu => "cpu",
            Provider::Cuda => "cuda",
        };
        match &self.auto {
            Some(why) => format!("provider {name} ({why})"),
            None => format!("provider {name}"),
        }
    }

    /// A session for the graph at `path` on the chosen provider. Under `"auto"`, a CUDA provider
    /// that the library has but cannot start (no GPU, no CUDA libraries) falls back to the CPU for
    /// this and every later graph, with a warning, so `"auto"` is never worse than `"cpu"`.
    fn session(&mut self, section: &OnnxSection, path: &Path) -> Result<Session, OnnxError> {
        let graph_err = |message: String| OnnxError::Graph {
            path: path.to_path_buf(),
            message,
        };
        let build = |provider: Provider| -> Result<Session, String> {
            let mut builder = Session::builder(self.env).map_err(|e| e.to_string())?;
            if section.threads > 0 {
                builder = builder
                    .with_intra_threads(section.threads)
                    .map_err(|e| e.to_string())?;
            }
            if provider == Provider::Cuda {
                builder = builder
                    .with_execution_providers([ort::ep::CUDA::default().build().error_on_failure()])
                    .map_err(|e| format!("cannot start the CUDA provider: {e}"))?;
            }
            builder.commit_from_file(path).map_err(|e| e.to_string())
        };
        match build(self.provider) {
            Ok(session) => Ok(session),
            Err(message) if self.provider == Provider::Cuda && self.auto.is_some() => {
                tracing::warn!(
                    "{}: the CUDA provider failed ({message}); running the graphs on the CPU",
                    path.display()
                );
                self.provider = Provider::Cpu;
                self.auto = Some(format!("auto: the CUDA provider failed: {message}"));
                build(Provider::Cpu).map_err(graph_err)
            }
            Err(message) => Err(graph_err(message)),
        }
    }
}

/// The provider for `setting`, given whether the library has CUDA and whether the command's
/// device is a GPU, with the reason under `"auto"`; `None` for `"cuda"` without CUDA.
fn choose_provider(
    setting: OnnxProvider,
    cuda: bool,
    gpu_device: Option<bool>,
) -> Option<(Provider, Option<String>)> {
    let auto = |p, why: &str| Some((p, Some(format!("auto: {why}"))));
    match (setting, cuda, gpu_device) {
        (OnnxProvider::Cpu, _, _) => Some((Provider::Cpu, None)),
        (OnnxProvider::Cuda, true, _) => Some((Provider::Cuda, None)),
        (OnnxProvider::Cuda, false, _) => None,
        (OnnxProvider::Auto, false, _) => auto(
            Provider::Cpu,
            "the ONNX Runtime library has no CUDA provider",
        ),
        (OnnxProvider::Auto, true, Some(false)) => auto(Provider::Cpu, "the device is the CPU"),
        (OnnxProvider::Auto, true, Some(true)) => auto(Provider::Cuda, "the device is a GPU"),
        (OnnxProvider::Auto, true, None) => {
            auto(Provider::Cuda, "the ONNX Runtime library has CUDA")
        }
    }
}

/// Where a graph output is put.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Place {
    /// The provider's own memory (the GPU's on CUDA): outputs that only feed another graph.
    Device,
    /// CPU memory: outputs the host reads (features, logits, scores).
    Host,
}

/// How frames are resized to the manifest's `frame` size.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ResizeMode {
    Nearest,
    /// Half-pixel centres, edge-clamped, no antialiasing (PyTorch's `align_corners=False`).
    Bilinear,
}

/// The precision a graph computes in. Either way its inputs and outputs are float32, as the
/// contract says: an fp16 export casts at its edges, so the host, its memory bank and the checks
/// are the same for both.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Precision {
    #[default]
    Fp32,
    Fp16,
}

/// `manifest.json` of an export folder (`models/README.md`).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub format: u32,
    pub model: String,
    /// `[H, W]` of the graph input (after resize and padding).
    pub resolution: [usize; 2],
    /// `[H, W]` frames are resized to before padding.
    pub frame: [usize; 2],
    pub resize: ResizeMode,
    pub feature_dim: usize,
    pub k_range: [usize; 2],
    pub graphs: BTreeMap<String, String>,
    /// Graphs that compute in float16 (`"fp16"`); a graph not named here is fp32.
    #[serde(default)]
    pub precision: BTreeMap<String, Precision>,
    pub dims: serde_json::Value,
    pub inference: serde_json::Value,
    #[serde(default)]
    pub source: serde_json::Value,
    #[serde(default)]
    pub exporter: serde_json::Value,
}

impl Manifest {
    /// Reads `dir/manifest.json` and checks it names `model`.
    pub fn load(dir: &Path, model: &str) -> Result<Self, OnnxError> {
        let path = dir.join("manifest.json");
        let err = |message: String| OnnxError::Manifest {
            path: path.clone(),
            message,
        };
        let text = std::fs::read_to_string(&path).map_err(|e| err(format!("cannot read: {e}")))?;
        let m: Self = serde_json::from_str(&text).map_err(|e| err(e.to_string()))?;
        if m.format != MANIFEST_FORMAT {
            return Err(err(format!(
                "format {} is not the one this octorm reads ({MANIFEST_FORMAT})",
                m.format
            )));
        }
        if m.model != model {
            return Err(err(format!(
                "is an export of `{}`, but objects.extractor = \"{model}\"",
                m.model
            )));
        }
        let [rh, rw] = m.resolution;
        let [fh, fw] = m.frame;
        if fh == 0 || fw == 0 || fh > rh || fw > rw {
            return Err(err(format!(
                "frame {fh}x{fw} must be non-empty and fit in resolution {rh}x{rw} (HxW)"
            )));
        }
        if m.feature_dim == 0 {
            return Err(err("feature_dim is 0".into()));
        }
        if let Some(name) = m.precision.keys().find(|n| !m.graphs.contains_key(*n)) {
            return Err(err(format!(
                "precision names `{name}`, which is not one of the graphs"
            )));
        }
        Ok(m)
    }

    /// The precision of graph `name` (fp32 unless the manifest says otherwise).
    pub fn precision(&self, name: &str) -> Precision {
        self.precision.get(name).copied().unwrap_or_default()
    }

    /// The `dims` or `inference` block as a model's own typed struct.
    pub fn block<T: serde::de::DeserializeOwned>(
        &self,
        dir: &Path,
        name: &str,
    ) -> Result<T, OnnxError> {
        let value = match name {
            "dims" => &self.dims,
            _ => &self.inference,
        };
        serde_json::from_value(value.clone()).map_err(|e| OnnxError::Manifest {
            path: dir.join("manifest.json"),
            message: format!("{name}: {e}"),
        })
    }

    /// The path of graph `name`, which must exist.
    pub fn graph_path(&self, dir: &Path, name: &str) -> Result<PathBuf, OnnxError> {
        let manifest = dir.join("manifest.json");
        let file = self.graphs.get(name).ok_or_else(|| OnnxError::Manifest {
            path: manifest.clone(),
            message: format!("graphs: no entry for `{name}`"),
        })?;
        let path = dir.join(file);
        if !path.is_file() {
            return Err(OnnxError::MissingGraph {
                path,
                graph: name.to_string(),
            });
        }
        Ok(path)
    }
}

/// One axis of a contract tensor.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dim {
    /// Fixed by the export (channels, spatial sizes) or by the run (K): a graph may leave it
    /// dynamic.
    Is(usize),
    /// Dynamic by contract (memory tokens, memory frames, pointers).
    Any,
}

impl std::fmt::Display for Dim {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Dim::Is(n) => write!(f, "{n}"),
            Dim::Any => write!(f, "?"),
        }
    }
}

/// Element types the contract uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Elem {
    F32,
    I64,
}

/// A named tensor of the contract.
#[derive(Debug, Clone)]
pub struct Port {
    pub name: &'static str,
    pub elem: Elem,
    pub dims: Vec<Dim>,
}

pub fn f32_port(name: &'static str, dims: &[Dim]) -> Port {
    Port {
        name,
        elem: Elem::F32,
        dims: dims.to_vec(),
    }
}

pub fn i64_port(name: &'static str, dims: &[Dim]) -> Port {
    Port {
        name,
        elem: Elem::I64,
        dims: dims.to_vec(),
    }
}

fn describe_dims(dims: &[Dim]) -> String {
    let d: Vec<String> = dims.iter().map(Dim::to_string).collect();
    format!("[{}]", d.join(", "))
}

/// A loaded graph, checked against its contract, with its IO binding.
pub struct Graph {
    pub name: &'static str,
    pub path: PathBuf,
    session: Session,
    /// Inputs stay bound between calls until rebound.
    binding: IoBinding,
    /// Where [`Place::Device`] and [`Place::Host`] outputs go.
    device_memory: MemoryInfo<'static>,
    host_memory: MemoryInfo<'static>,
    /// Time spent binding and running, and the number of runs, for `octorm bench extractor`.
    pub busy: std::time::Duration,
    pub calls: u64,
}

impl std::fmt::Debug for Graph {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Graph")
            .field("name", &self.name)
            .field("path", &self.path)
            .finish()
    }
}

impl Graph {
    /// Loads graph `name` of the manifest on the backend's provider and checks its inputs and
    /// outputs.
    pub fn load(
        backend: &mut Backend,
        section: &OnnxSection,
        manifest: &Manifest,
        dir: &Path,
        name: &'static str,
        inputs: &[Port],
        outputs: &[Port],
    ) -> Result<Self, OnnxError> {
        let path = manifest.graph_path(dir, name)?;
        let graph_err = |message: String| OnnxError::Graph {
            path: path.clone(),
            message,
        };
        // ONNX Runtime's CPU kernels are mostly float32 only, so an fp16 graph there would fail
        // on its first half-precision node or be emulated slowly: refuse it up front.
        let refuse_fp16 = |backend: &Backend| {
            if manifest.precision(name) == Precision::Fp16 && backend.provider == Provider::Cpu {
                return Err(OnnxError::Fp16OnCpu {
                    path: dir.join("manifest.json"),
                    graph: name.to_string(),
                    chosen: backend.describe(),
                });
            }
            Ok(())
        };
        refuse_fp16(backend)?;
        let session = backend.session(section, &path)?;
        // Under "auto" a CUDA provider that failed to start has left the graphs on the CPU.
        refuse_fp16(backend)?;
        check_ports(&path, "input", session.inputs(), inputs)?;
        check_ports(&path, "output", session.outputs(), outputs)?;
        let memory = |device| {
            MemoryInfo::new(device, 0, AllocatorType::Device, MemoryType::Default)
                .map_err(|e| graph_err(e.to_string()))
        };
        let host_memory = memory(AllocationDevice::CPU)?;
        let device_memory = match backend.provider {
            Provider::Cpu => memory(AllocationDevice::CPU)?,
            Provider::Cuda => memory(AllocationDevice::CUDA)?,
        };
        let binding = session
            .create_binding()
            .map_err(|e| graph_err(e.to_string()))?;
        Ok(Self {
            name,
            path,
            session,
            binding,
            device_memory,
            host_memory,
            busy: std::time::Duration::ZERO,
            calls: 0,
        })
    }

    /// Binds `value` to input `input` for this and every later [`Graph::run`] until it is
    /// rebound. An owned tensor is not copied on the CPU; on CUDA a host tensor is copied to the
    /// GPU here, once, and a device tensor not at all.
    pub fn bind<T: ValueTypeMarker + ?Sized>(
        &mut self,
        input: &str,
        value: &Value<T>,
    ) -> Result<(), OnnxError> {
        let started = std::time::Instant::now();
        self.binding
            .bind_input(input, value)
            .map_err(|e| OnnxError::Run {
                graph: self.name.to_string(),
                message: format!("cannot bind input `{input}`: {e}"),
            })?;
        self.busy += started.elapsed();
        Ok(())
    }

    /// Runs the graph on the bound inputs and returns `outputs` (name, expected shape, place),
    /// in that order.
    pub fn run(
        &mut self,
        outputs: &[(&str, &[usize], Place)],
    ) -> Result<Vec<Tensor<f32>>, OnnxError> {
        let name = self.name;
        let run_err = |message: String| OnnxError::Run {
            graph: name.to_string(),
            message,
        };
        let started = std::time::Instant::now();
        // Fresh output buffers on every run: a bound output is otherwise written in place by the
        // next run, and the hosts keep outputs (sensory, memory) and feed them back as inputs.
        self.binding.clear_outputs();
        for (tensor, _, place) in outputs {
            let memory = match place {
                Place::Device => &self.device_memory,
                Place::Host => &self.host_memory,
            };
            self.binding
                .bind_output_to_device(*tensor, memory)
                .map_err(|e| run_err(format!("cannot bind output `{tensor}`: {e}")))?;
        }
        let mut out = self
            .session
            .run_binding(&self.binding)
            .map_err(|e| run_err(e.to_string()))?;
        let values = outputs
            .iter()
            .map(|(tensor, shape, _)| take(name, &mut out, tensor, shape))
            .collect();
        self.busy += started.elapsed();
        self.calls += 1;
        values
    }

    /// `(name, time in run, calls)` since the last call; resets the counters.
    pub fn take_timing(&mut self) -> (String, std::time::Duration, u64) {
        let t = (self.name.to_string(), self.busy, self.calls);
        self.busy = std::time::Duration::ZERO;
        self.calls = 0;
        t
    }
}

/// Takes output `tensor` of graph `graph` out of `outputs`, checking its shape.
fn take(
    graph: &str,
    outputs: &mut SessionOutputs<'_>,
    tensor: &str,
    expected: &[usize],
) -> Result<Tensor<f32>, OnnxError> {
    let run_err = |message: String| OnnxError::Run {
        graph: graph.to_string(),
        message,
    };
    let value = outputs
        .remove(tensor)
        .ok_or_else(|| run_err(format!("no output `{tensor}`")))?
        .downcast::<TensorValueType<f32>>()
        .map_err(|e| run_err(format!("{tensor}: {e}")))?;
    let found: Vec<i64> = value.shape().iter().copied().collect();
    if found.len() != expected.len() || found.iter().zip(expected).any(|(&f, &e)| f != e as i64) {
        return Err(OnnxError::OutputShape {
            graph: graph.to_string(),
            tensor: tensor.to_string(),
            expected: expected.to_vec(),
            found,
        });
    }
    Ok(value)
}

fn check_ports(
    path: &Path,
    kind: &str,
    found: &[ort::value::Outlet],
    want: &[Port],
) -> Result<(), OnnxError> {
    let contract_err = |tensor: String, expected: String, found: String| OnnxError::Contract {
        path: path.to_path_buf(),
        tensor,
        expected,
        found,
    };
    let names: Vec<&str> = found.iter().map(|o| o.name()).collect();
    for port in want {
        let Some(outlet) = found.iter().find(|o| o.name() == port.name) else {
            return Err(contract_err(
                format!("{kind} `{}`", port.name),
                format!("an {kind} named `{}`", port.name),
                format!("{kind}s [{}]", names.join(", ")),
            ));
        };
        let ValueType::Tensor { ty, shape, .. } = outlet.dtype() else {
            return Err(contract_err(
                format!("{kind} `{}`", port.name),
                "a tensor".into(),
                format!("{:?}", outlet.dtype()),
            ));
        };
        let want_ty = match port.elem {
            Elem::F32 => TensorElementType::Float32,
            Elem::I64 => TensorElementType::Int64,
        };
        let dims: Vec<i64> = shape.iter().copied().collect();
        let dims_ok = dims.len() == port.dims.len()
            && dims.iter().zip(&port.dims).all(|(&d, want)| match want {
                Dim::Any => true,
                Dim::Is(n) => d < 0 || d == (*n) as i64,
            });
        if *ty != want_ty || !dims_ok {
            let shown: Vec<String> = dims
                .iter()
                .map(|&d| if d < 0 { "?".into() } else { d.to_string() })
                .collect();
            let hint = if *ty == TensorElementType::Float16 {
                " (an fp16 export keeps float32 inputs and outputs; see `precision` in models/README.md)"
            } else {
                ""
            };
            return Err(contract_err(
                format!("{kind} `{}`", port.name),
                format!("{:?} {}{hint}", port.elem, describe_dims(&port.dims)),
                format!("{ty:?} [{}]", shown.join(", ")),
            ));
        }
    }
    if let Some(extra) = names.iter().find(|n| !want.iter().any(|p| p.name == **n)) {
        let expected: Vec<&str> = want.iter().map(|p| p.name).collect();
        return Err(contract_err(
            format!("{kind} `{extra}`"),
            format!("{kind}s [{}]", expected.join(", ")),
            format!("{kind}s [{}]", names.join(", ")),
        ));
    }
    Ok(())
}

/// An owned `f32` tensor on the CPU, taking `data` without a copy.
pub fn tensor(shape: &[usize], data: Vec<f32>) -> Result<Tensor<f32>, OnnxError> {
    Tensor::from_array((shape, data)).map_err(|e| OnnxError::Run {
        graph: "(input)".into(),
        message: e.to_string(),
    })
}

/// An owned `i64` tensor on the CPU, taking `data` without a copy.
pub fn tensor_i64(shape: &[usize], data: Vec<i64>) -> Result<Tensor<i64>, OnnxError> {
    Tensor::from_array((shape, data)).map_err(|e| OnnxError::Run {
        graph: "(input)".into(),
        message: e.to_string(),
    })
}

/// The values of `t` on the host: borrowed where the CPU can read them (every tensor on the CPU
/// provider, and [`Place::Host`] outputs), else copied off the device.
pub fn host(t: &Tensor<f32>) -> Result<Cow<'_, [f32]>, OnnxError> {
    let err = |e: ort::Error| OnnxError::Run {
        graph: "(device copy)".into(),
        message: e.to_string(),
    };
    if t.memory_info().is_cpu_accessible() {
        return Ok(Cow::Borrowed(t.try_extract_tensor::<f32>().map_err(err)?.1));
    }
    let on_cpu = t.to(AllocationDevice::CPU, 0).map_err(err)?;
    Ok(Cow::Owned(
        on_cpu.try_extract_tensor::<f32>().map_err(err)?.1.to_vec(),
    ))
}

/// Turns environment frames into graph images: resize to the manifest's `frame`, scale to
/// `[0, 1]`, zero-pad to `resolution` with the smaller half of the padding top and left.
#[derive(Debug, Clone)]
pub struct Preprocess {
    pub frame: [usize; 2],
    pub resolution: [usize; 2],
    pub resize: ResizeMode,
    /// `(top, left)` padding.
    pub pad: (usize, usize),
}

impl Preprocess {
    pub fn new(m: &Manifest) -> Self {
        let pad = (
            (m.resolution[0] - m.frame[0]) / 2,
            (m.resolution[1] - m.frame[1]) / 2,
        );
        Self {
            frame: m.frame,
            resolution: m.resolution,
            resize: m.resize,
            pad,
        }
    }

    /// `[1, 3, H, W]` image, RGB in `[0, 1]`.
    pub fn image(&self, frame: &Frame) -> Vec<f32> {
        let [rh, rw] = self.resolution;
        let [fh, fw] = self.frame;
        let mut chw = vec![0.0f32; 3 * fh * fw];
        for c in 0..3 {
            let plane: Vec<f32> = (0..frame.width * frame.height)
                .map(|i| frame.data[i * 3 + c] as f32 / 255.0)
                .collect();
            let out = &mut chw[c * fh * fw..(c + 1) * fh * fw];
            match self.resize {
                _ if frame.height == fh && frame.width == fw => out.copy_from_slice(&plane),
                ResizeMode::Bilinear => bilinear(&plane, frame.height, frame.width, fh, fw, out),
                ResizeMode::Nearest => nearest(&plane, frame.height, frame.width, fh, fw, out),
            }
        }
        let mut img = vec![0.0f32; 3 * rh * rw];
        let (top, left) = self.pad;
        for c in 0..3 {
            for y in 0..fh {
                let src = &chw[c * fh * fw + y * fw..c * fh * fw + (y + 1) * fw];
                let o = c * rh * rw + (y + top) * rw + left;
                img[o..o + fw].copy_from_slice(src);
            }
        }
        img
    }

    /// One-hot object masks `[K, H, W]` (padded) from an id mask of any size (nearest).
    pub fn masks(&self, mask: &Mask, k: usize) -> Vec<f32> {
        let [rh, rw] = self.resolution;
        let [fh, fw] = self.frame;
        let (top, left) = self.pad;
        let mut out = vec![0.0f32; k * rh * rw];
        for y in 0..fh {
            let sy = nearest_index(y, fh, mask.height);
            for x in 0..fw {
                let sx = nearest_index(x, fw, mask.width);
                let id = mask.get(sx, sy) as usize;
                if (1..=k).contains(&id) {
                    out[(id - 1) * rh * rw + (y + top) * rw + x + left] = 1.0;
                }
            }
        }
        out
    }

    /// Object ids per pixel of a `width x height` frame, from per-class maps `[C, H, W]`
    /// (padded, class 0 = background) by argmax, sampled at the nearest model pixel.
    pub fn id_mask(
        &self,
        classes: &[f32],
        num_classes: usize,
        width: usize,
        height: usize,
    ) -> Mask {
        let [rh, rw] = self.resolution;
        let [fh, fw] = self.frame;
        let (top, left) = self.pad;
        let mut mask = Mask::new(width, height);
        for y in 0..height {
            let my = nearest_index(y, height, fh) + top;
            for x in 0..width {
                let mx = nearest_index(x, width, fw) + left;
                let mut best = 0;
                let mut best_v = f32::NEG_INFINITY;
                for c in 0..num_classes {
                    let v = classes[c * rh * rw + my * rw + mx];
                    if v > best_v {
                        best_v = v;
                        best = c;
                    }
                }
                mask.data[y * width + x] = best as u8;
            }
        }
        mask
    }
}

/// The source index nearest-neighbour resizing reads for output index `i`
/// (`floor((i + 0.5) * src / dst)`).
pub fn nearest_index(i: usize, dst: usize, src: usize) -> usize {
    (((i as f64 + 0.5) * src as f64 / dst as f64).floor() as usize).min(src - 1)
}

fn nearest(src: &[f32], sh: usize, sw: usize, dh: usize, dw: usize, out: &mut [f32]) {
    for y in 0..dh {
        let sy = nearest_index(y, dh, sh);
        for x in 0..dw {
            out[y * dw + x] = src[sy * sw + nearest_index(x, dw, sw)];
        }
    }
}

/// Bilinear taps of output index `i`: `(i0, i1, weight of i1)`, half-pixel centres, clamped.
fn taps(i: usize, dst: usize, src: usize) -> (usize, usize, f32) {
    let scale = src as f32 / dst as f32;
    let s = ((i as f32 + 0.5) * scale - 0.5).max(0.0);
    let i0 = (s.floor() as usize).min(src - 1);
    let i1 = (i0 + 1).min(src - 1);
    (i0, i1, s - i0 as f32)
}

/// Bilinear resize of one plane (PyTorch's `align_corners=False`, no antialiasing).
pub fn bilinear(src: &[f32], sh: usize, sw: usize, dh: usize, dw: usize, out: &mut [f32]) {
    let cols: Vec<(usize, usize, f32)> = (0..dw).map(|x| taps(x, dw, sw)).collect();
    for y in 0..dh {
        let (y0, y1, ly) = taps(y, dh, sh);
        let r0 = &src[y0 * sw..(y0 + 1) * sw];
        let r1 = &src[y1 * sw..(y1 + 1) * sw];
        for (x, &(x0, x1, lx)) in cols.iter().enumerate() {
            let top = r0[x0] * (1.0 - lx) + r0[x1] * lx;
            let bottom = r1[x0] * (1.0 - lx) + r1[x1] * lx;
            out[y * dw + x] = top * (1.0 - ly) + bottom * ly;
        }
    }
}

pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn auto_follows_the_library_and_the_device() {
        use OnnxProvider::{Auto, Cpu, Cuda};
        let got = |s, cuda, gpu| choose_provider(s, cuda, gpu).map(|(p, _)| p);
        assert_eq!(got(Auto, true, Some(true)), Some(Provider::Cuda));
        assert_eq!(got(Auto, true, None), Some(Provider::Cuda));
        assert_eq!(got(Auto, true, Some(false)), Some(Provider::Cpu));
        assert_eq!(got(Auto, false, Some(true)), Some(Provider::Cpu));
        assert_eq!(got(Cpu, true, Some(true)), Some(Provider::Cpu));
        assert_eq!(got(Cuda, true, Some(false)), Some(Provider::Cuda));
        assert_eq!(got(Cuda, false, Some(true)), None);
        let why = choose_provider(Auto, true, Some(false)).unwrap().1.unwrap();
        assert_eq!(why, "auto: the device is the CPU");
    }

    #[test]
    fn bilinear_upsampling_matches_half_pixel_values() {
        // 1-D [0, 1] upsampled x2 with half-pixel centres: 0, 0.25, 0.75, 1.
        let mut out = vec![0.0; 4];
        bilinear(&[0.0, 1.0], 1, 2, 1, 4, &mut out);
        assert_eq!(out, [0.0, 0.25, 0.75, 1.0]);
    }

    #[test]
    fn nearest_doubles_each_pixel() {
        let mut out = vec![0.0; 4];
        nearest(&[1.0, 2.0], 1, 2, 1, 4, &mut out);
        assert_eq!(out, [1.0, 1.0, 2.0, 2.0]);
    }

    #[test]
    fn padding_puts_the_smaller_half_top_left() {
        let p = Preprocess {
            frame: [1, 1],
            resolution: [4, 3],
            resize: ResizeMode::Nearest,
            pad: ((4 - 1) / 2, (3 - 1) / 2),
        };
        let frame = Frame {
            width: 1,
            height: 1,
            data: vec![255, 0, 0],
        };
        let img = p.image(&frame);
        // Red channel: the pixel lands at row 1, column 1.
        assert_eq!(img[3 + 1], 1.0);
        assert_eq!(img.iter().sum::<f32>(), 1.0);
    }
}
