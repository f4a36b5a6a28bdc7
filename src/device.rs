//! Choosing the compute device at run time: `--device auto|flex|cuda[:N]|wgpu[:gpu|:cpu]`.
//!
//! The backends are cargo features (flex is always built); asking for one that was not built in
//! is an error that names the feature to build with, never a panic deep inside burn.
//!
//! wgpu reaches real GPUs and software rasterizers alike (Mesa's lavapipe/llvmpipe, WARP), and
//! a software adapter runs the world model about 20 times slower than flex. So `auto` takes
//! wgpu only when it finds a GPU adapter, `wgpu:gpu` insists on one, `wgpu:cpu` asks for the
//! software adapter by name (how the tests run wgpu on a machine without a GPU), and plain
//! `wgpu` takes a GPU where there is one and the software adapter otherwise, with a warning.

use burn::tensor::Device;
use std::fmt;
use std::str::FromStr;
use std::sync::OnceLock;

/// Which wgpu adapter a `wgpu` device asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum WgpuAdapter {
    /// A GPU adapter if there is one, else the software (CPU) adapter.
    Any,
    /// A GPU adapter (discrete, then integrated, then virtual), or an error.
    Gpu,
    /// The software adapter that the graphics API reports as a CPU.
    Cpu,
}

/// A `--device` value, parsed but not yet opened.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DeviceChoice {
    /// CUDA when built in; else wgpu when built in and a GPU adapter exists; else flex.
    #[default]
    Auto,
    Flex,
    Cuda(usize),
    Wgpu(WgpuAdapter),
}

#[derive(Debug, Clone, thiserror::Error, PartialEq, Eq)]
pub enum DeviceError {
    #[error(
        "unknown device `{0}`; accepted: auto, flex, cuda, cuda:N (N = GPU index), wgpu, wgpu:gpu, wgpu:cpu"
    )]
    Unknown(String),
    #[error(
        "this octorm was built without the `{0}` backend; rebuild with `cargo build --release --features {0}` (built in: {1})"
    )]
    NotCompiled(&'static str, String),
    #[error(
        "wgpu found no GPU adapter ({0}); install the GPU's Vulkan driver (its ICD manifest goes in /usr/share/vulkan/icd.d or /etc/vulkan/icd.d), or run on the software adapter with --device wgpu:cpu"
    )]
    NoGpuAdapter(String),
    #[error("wgpu cannot open {0}")]
    Wgpu(String),
}

impl FromStr for DeviceChoice {
    type Err = DeviceError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let s = s.trim().to_ascii_lowercase();
        match s.as_str() {
            "auto" => Ok(Self::Auto),
            "flex" | "cpu" => Ok(Self::Flex),
            "cuda" => Ok(Self::Cuda(0)),
            "wgpu" => Ok(Self::Wgpu(WgpuAdapter::Any)),
            "wgpu:gpu" => Ok(Self::Wgpu(WgpuAdapter::Gpu)),
            "wgpu:cpu" => Ok(Self::Wgpu(WgpuAdapter::Cpu)),
            _ => s
                .strip_prefix("cuda:")
                .and_then(|n| n.parse().ok())
                .map(Self::Cuda)
                .ok_or(DeviceError::Unknown(s)),
        }
    }
}

impl fmt::Display for DeviceChoice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Auto => write!(f, "auto"),
            Self::Flex => write!(f, "flex"),
            Self::Cuda(n) => write!(f, "cuda:{n}"),
            Self::Wgpu(WgpuAdapter::Any) => write!(f, "wgpu"),
            Self::Wgpu(WgpuAdapter::Gpu) => write!(f, "wgpu:gpu"),
            Self::Wgpu(WgpuAdapter::Cpu) => write!(f, "wgpu:cpu"),
        }
    }
}

/// The backends this binary was built with, best first.
pub fn compiled_backends() -> Vec<&'static str> {
    let mut v = Vec::new();
    if cfg!(feature = "cuda") {
        v.push("cuda");
    }
    if cfg!(feature = "wgpu") {
        v.push("wgpu");
    }
    v.push("flex");
    v
}

/// What the graphics API says about the adapter a wgpu device runs on.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AdapterInfo {
    /// e.g. "NVIDIA GeForce RTX 4090" or "llvmpipe (LLVM 15.0.6, 256 bits)".
    pub name: String,
    /// wgpu's device type: DiscreteGpu, IntegratedGpu, VirtualGpu, Cpu or Other.
    pub device_type: String,
    /// The graphics API: Vulkan, Metal, Dx12, Gl.
    pub backend: String,
    /// Driver name and version, as the driver reports them.
    pub driver: String,
}

impl AdapterInfo {
    /// Whether this is a software rasterizer rather than a GPU.
    pub fn is_software(&self) -> bool {
        self.device_type == "Cpu"
    }
}

impl fmt::Display for AdapterInfo {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} ({}, {}, driver {})",
            self.name, self.device_type, self.backend, self.driver
        )
    }
}

impl DeviceChoice {
    /// `Auto` made concrete for this build and machine. With wgpu built in this looks for a
    /// GPU adapter (opening it; the result is kept for the process, so `open` reuses it).
    pub fn concrete(self) -> Self {
        match self {
            Self::Auto if cfg!(feature = "cuda") => Self::Cuda(0),
            Self::Auto if cfg!(feature = "wgpu") => {
                static AUTO: OnceLock<DeviceChoice> = OnceLock::new();
                *AUTO.get_or_init(|| match wgpu::open(WgpuAdapter::Gpu) {
                    Ok(_) => Self::Wgpu(WgpuAdapter::Gpu),
                    Err(e) => {
                        tracing::info!("--device auto: {e}; using flex");
                        Self::Flex
                    }
                })
            }
            Self::Auto => Self::Flex,
            other => other,
        }
    }

    /// Whether the device computes on a GPU (what `objects.onnx.provider = "auto"` follows).
    /// wgpu on the software adapter is not one.
    pub fn is_gpu(self) -> bool {
        match self.concrete() {
            Self::Cuda(_) => true,
            Self::Wgpu(adapter) => adapter_info(adapter).is_some_and(|a| !a.is_software()),
            Self::Flex | Self::Auto => false,
        }
    }

    /// Opens the device (without autodiff; training code calls `.autodiff()` on it).
    pub fn open(self) -> Result<Device, DeviceError> {
        self.open_with_adapter().map(|(device, _)| device)
    }

    /// What a run's log says about its device: the concrete choice and, for wgpu, the adapter
    /// (`wgpu:gpu on NVIDIA H100 (DiscreteGpu, Vulkan, driver ...)`).
    pub fn describe(self, adapter: Option<&AdapterInfo>) -> String {
        match adapter {
            Some(adapter) => format!("{} on {adapter}", self.concrete()),
            None => self.concrete().to_string(),
        }
    }

    /// Opens the device and, for wgpu, says which adapter it runs on.
    pub fn open_with_adapter(self) -> Result<(Device, Option<AdapterInfo>), DeviceError> {
        match self.concrete() {
            Self::Flex | Self::Auto => Ok((Device::flex(), None)),
            Self::Cuda(_n) => {
                #[cfg(feature = "cuda")]
                return Ok((Device::cuda(_n), None));
                #[cfg(not(feature = "cuda"))]
                Err(DeviceError::NotCompiled(
                    "cuda",
                    compiled_backends().join(", "),
                ))
            }
            Self::Wgpu(adapter) => wgpu::open(adapter).map(|(device, info)| (device, Some(info))),
        }
    }
}

/// The adapter a wgpu device runs on (opening it, if this process has not yet), or `None`
/// where it cannot be opened.
fn adapter_info(adapter: WgpuAdapter) -> Option<AdapterInfo> {
    wgpu::open(adapter).ok().map(|(_, info)| info)
}

/// Without the feature every wgpu device is an error naming it.
#[cfg(not(feature = "wgpu"))]
mod wgpu {
    use super::{AdapterInfo, DeviceError, WgpuAdapter, compiled_backends};
    use burn::tensor::Device;

    pub(super) fn open(_: WgpuAdapter) -> Result<(Device, AdapterInfo), DeviceError> {
        Err(DeviceError::NotCompiled(
            "wgpu",
            compiled_backends().join(", "),
        ))
    }
}

#[cfg(feature = "wgpu")]
mod wgpu {
    use super::{AdapterInfo, DeviceError, WgpuAdapter};
    use burn::tensor::wgpu::{WgpuBackend, WgpuInitError};
    use burn::tensor::{Device, DeviceKind};
    use std::sync::{Mutex, Once};

    type Opened = Result<(Device, AdapterInfo), DeviceError>;

    /// Vulkan on Linux, where every GPU worth computing on has a Vulkan driver: wgpu's
    /// automatic choice also probes OpenGL through EGL, which prints EGL errors on a headless
    /// machine and doubles every adapter search. Elsewhere wgpu picks (Metal, DX12).
    #[cfg(target_os = "linux")]
    const GRAPHICS_API: WgpuBackend = WgpuBackend::Vulkan;
    #[cfg(not(target_os = "linux"))]
    const GRAPHICS_API: WgpuBackend = WgpuBackend::Auto;

    /// Every adapter kind this process has tried, with what came of it. burn registers a wgpu
    /// runtime once per kind and refuses a second `init`, so each kind is opened once and the
    /// device handed out again.
    static OPENED: Mutex<Vec<(DeviceKind, Opened)>> = Mutex::new(Vec::new());

    pub(super) fn open(adapter: WgpuAdapter) -> Opened {
        let gpu = || {
            let mut tried = Vec::new();
            for kind in [
                DeviceKind::DiscreteGpu(0),
                DeviceKind::IntegratedGpu(0),
                DeviceKind::VirtualGpu(0),
            ] {
                match open_kind(kind) {
                    Ok(opened) => return Ok(opened),
                    Err(e) => tried.push(e),
                }
            }
            Err(tried)
        };
        match adapter {
            WgpuAdapter::Gpu => gpu().map_err(no_gpu),
            WgpuAdapter::Cpu => open_kind(DeviceKind::Cpu),
            WgpuAdapter::Any => gpu().or_else(|tried| {
                let (device, info) = open_kind(DeviceKind::Cpu).map_err(|_| no_gpu(tried))?;
                // Once: a command asks for its device more than once (open, is_gpu, concrete).
                static WARNED: Once = Once::new();
                WARNED.call_once(|| {
                    tracing::warn!(
                        "wgpu found no GPU adapter and runs on the software adapter {info}: expect it to be far slower than --device flex"
                    )
                });
                Ok((device, info))
            }),
        }
    }

    /// Why no GPU kind opened, from the first (discrete) attempt: wgpu lists every adapter
    /// it saw there.
    fn no_gpu(tried: Vec<DeviceError>) -> DeviceError {
        let seen = tried
            .into_iter()
            .next()
            .map_or_else(|| "no adapter".into(), |e| e.to_string());
        DeviceError::NoGpuAdapter(seen)
    }

    fn open_kind(kind: DeviceKind) -> Opened {
        let mut opened = OPENED.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((_, result)) = opened.iter().find(|(k, _)| *k == kind) {
            return result.clone();
        }
        let result = Device::wgpu_options()
            .device_kind(kind.clone())
            .graphics_api(GRAPHICS_API)
            .init_with_setup()
            .map(|(device, setup)| {
                let a = setup.adapter.get_info();
                let info = AdapterInfo {
                    name: a.name,
                    device_type: format!("{:?}", a.device_type),
                    backend: format!("{:?}", a.backend),
                    driver: format!("{} {}", a.driver, a.driver_info).trim().to_string(),
                };
                tracing::info!("wgpu opened {info}");
                (device, info)
            })
            .map_err(|e| describe(&kind, e));
        opened.push((kind, result.clone()));
        result
    }

    fn describe(kind: &DeviceKind, e: WgpuInitError) -> DeviceError {
        DeviceError::Wgpu(match e {
            // wgpu's own message lists every adapter it saw, each as a long Debug struct;
            // their names and types are what a person needs.
            WgpuInitError::AdapterUnavailable { message, .. } => {
                format!("a {kind:?} adapter: {}", adapter_summary(&message))
            }
            other => format!("a {kind:?} adapter: {other}"),
        })
    }

    /// "No Discrete GPU device found, adapters [AdapterInfo { name: "llvmpipe ..", ..,
    /// device_type: Cpu, .. }]" to "No Discrete GPU device found; adapters: llvmpipe .. (Cpu)".
    fn adapter_summary(message: &str) -> String {
        let Some((head, list)) = message.split_once(", adapters [") else {
            if message.contains("no adapter found") {
                return format!(
                    "{message} (is the Vulkan loader libvulkan.so.1 installed, with a driver?)"
                );
            }
            return message.to_string();
        };
        let field = |entry: &str, key: &str| {
            let rest = entry[entry.find(key)? + key.len()..].trim_start();
            // Names hold commas ("llvmpipe (LLVM 15.0.6, 256 bits)"): a quoted value ends at
            // its closing quote.
            let value = match rest.strip_prefix('"') {
                Some(quoted) => &quoted[..quoted.find('"').unwrap_or(quoted.len())],
                None => &rest[..rest.find([',', '}']).unwrap_or(rest.len())],
            };
            Some(value.trim().to_string())
        };
        let adapters: Vec<String> = list
            .split("AdapterInfo {")
            .skip(1)
            .map(|entry| {
                let name = field(entry, "name: ").unwrap_or_default();
                let kind = field(entry, "device_type: ").unwrap_or_default();
                format!("{name} ({kind})")
            })
            .collect();
        if adapters.is_empty() {
            format!("{head}; no adapters at all (is libvulkan.so.1 installed?)")
        } else {
            format!("{head}; adapters: {}", adapters.join(", "))
        }
    }

    #[cfg(test)]
    mod tests {
        #[test]
        fn adapter_lists_are_shortened_to_names_and_types() {
            let msg = r#"No Discrete GPU device found, adapters [AdapterInfo { name: "llvmpipe (LLVM 15.0.6, 256 bits)", vendor: 65541, device: 0, device_type: Cpu, driver: "llvmpipe" }, AdapterInfo { name: "X", device_type: IntegratedGpu }]"#;
            assert_eq!(
                super::adapter_summary(msg),
                "No Discrete GPU device found; adapters: llvmpipe (LLVM 15.0.6, 256 bits) (Cpu), X (IntegratedGpu)"
            );
            assert_eq!(
                super::adapter_summary("No Discrete GPU device found, adapters []"),
                "No Discrete GPU device found; no adapters at all (is libvulkan.so.1 installed?)"
            );
            assert_eq!(super::adapter_summary("other"), "other");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_every_form() {
        assert_eq!("auto".parse(), Ok(DeviceChoice::Auto));
        assert_eq!("flex".parse(), Ok(DeviceChoice::Flex));
        assert_eq!("cuda".parse(), Ok(DeviceChoice::Cuda(0)));
        assert_eq!("CUDA:2".parse(), Ok(DeviceChoice::Cuda(2)));
        assert_eq!("wgpu".parse(), Ok(DeviceChoice::Wgpu(WgpuAdapter::Any)));
        assert_eq!("wgpu:gpu".parse(), Ok(DeviceChoice::Wgpu(WgpuAdapter::Gpu)));
        assert_eq!("Wgpu:CPU".parse(), Ok(DeviceChoice::Wgpu(WgpuAdapter::Cpu)));
        for bad in ["cuda:x", "tpu", "wgpu:1", "wgpu:"] {
            assert!(
                matches!(bad.parse::<DeviceChoice>(), Err(DeviceError::Unknown(_))),
                "{bad}"
            );
        }
        for s in ["auto", "flex", "cuda:3", "wgpu", "wgpu:gpu", "wgpu:cpu"] {
            assert_eq!(s.parse::<DeviceChoice>().unwrap().to_string(), s);
        }
    }

    #[test]
    fn flex_opens_and_computes() {
        use burn::tensor::Tensor;
        let (device, adapter) = DeviceChoice::Flex.open_with_adapter().unwrap();
        assert_eq!(adapter, None);
        let x = Tensor::<2>::ones([2, 3], &device);
        let s: f32 = x.sum().into_scalar();
        assert_eq!(s, 6.0);
    }

    #[cfg(not(feature = "cuda"))]
    #[test]
    fn missing_backend_names_the_feature() {
        let err = DeviceChoice::Cuda(0).open().unwrap_err();
        assert!(err.to_string().contains("--features cuda"), "{err}");
        #[cfg(not(feature = "wgpu"))]
        for adapter in [WgpuAdapter::Any, WgpuAdapter::Gpu, WgpuAdapter::Cpu] {
            let err = DeviceChoice::Wgpu(adapter).open().unwrap_err();
            assert!(err.to_string().contains("--features wgpu"), "{err}");
        }
    }

    /// Without CUDA, `auto` is wgpu exactly when a GPU adapter opens (and then it is a GPU
    /// device), and flex otherwise: never the software adapter.
    #[cfg(not(feature = "cuda"))]
    #[test]
    fn auto_never_takes_a_software_adapter() {
        let concrete = DeviceChoice::Auto.concrete();
        let gpu = DeviceChoice::Wgpu(WgpuAdapter::Gpu).open_with_adapter();
        match &gpu {
            Ok((_, Some(info))) => {
                assert!(!info.is_software(), "{info}");
                assert_eq!(concrete, DeviceChoice::Wgpu(WgpuAdapter::Gpu));
                assert!(DeviceChoice::Auto.is_gpu());
            }
            Ok((_, None)) => panic!("a wgpu device without its adapter"),
            Err(e) => {
                assert_eq!(concrete, DeviceChoice::Flex, "{e}");
                assert!(!DeviceChoice::Auto.is_gpu());
                assert_eq!(DeviceChoice::Auto.open_with_adapter().unwrap().1, None);
            }
        }
        if !cfg!(feature = "wgpu") {
            assert!(
                matches!(gpu, Err(DeviceError::NotCompiled("wgpu", _))),
                "{gpu:?}"
            );
        }
    }
}
