//! Choosing the compute device at run time: `--device auto|flex|cuda[:N]|wgpu`.
//!
//! The backends are cargo features (flex is always built); asking for one that was not built in
//! is an error that names the feature to build with, never a panic deep inside burn.

use burn::tensor::Device;
use std::fmt;
use std::str::FromStr;

/// A `--device` value, parsed but not yet opened.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DeviceChoice {
    /// The best backend compiled in: CUDA, then wgpu, then flex.
    #[default]
    Auto,
    Flex,
    Cuda(usize),
    Wgpu,
}

#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum DeviceError {
    #[error("unknown device `{0}`; accepted: auto, flex, cuda, cuda:N (N = GPU index), wgpu")]
    Unknown(String),
    #[error(
        "this octorm was built without the `{0}` backend; rebuild with `cargo build --release --features {0}` (built in: {1})"
    )]
    NotCompiled(&'static str, String),
}

impl FromStr for DeviceChoice {
    type Err = DeviceError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let s = s.trim().to_ascii_lowercase();
        match s.as_str() {
            "auto" => Ok(Self::Auto),
            "flex" | "cpu" => Ok(Self::Flex),
            "cuda" => Ok(Self::Cuda(0)),
            "wgpu" => Ok(Self::Wgpu),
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
            Self::Wgpu => write!(f, "wgpu"),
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

impl DeviceChoice {
    /// `Auto` made concrete for this build.
    pub fn concrete(self) -> Self {
        match self {
            Self::Auto if cfg!(feature = "cuda") => Self::Cuda(0),
            Self::Auto if cfg!(feature = "wgpu") => Self::Wgpu,
            Self::Auto => Self::Flex,
            other => other,
        }
    }

    /// Whether the device computes on a GPU (what `objects.onnx.provider = "auto"` follows).
    pub fn is_gpu(self) -> bool {
        matches!(self.concrete(), Self::Cuda(_) | Self::Wgpu)
    }

    /// Opens the device (without autodiff; training code calls `.autodiff()` on it).
    pub fn open(self) -> Result<Device, DeviceError> {
        let missing = |name| DeviceError::NotCompiled(name, compiled_backends().join(", "));
        match self.concrete() {
            Self::Flex | Self::Auto => Ok(Device::flex()),
            Self::Cuda(_n) => {
                #[cfg(feature = "cuda")]
                return Ok(Device::cuda(_n));
                #[cfg(not(feature = "cuda"))]
                Err(missing("cuda"))
            }
            Self::Wgpu => {
                #[cfg(feature = "wgpu")]
                return Ok(Device::wgpu(Default::default()));
                #[cfg(not(feature = "wgpu"))]
                Err(missing("wgpu"))
            }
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
        assert_eq!("wgpu".parse(), Ok(DeviceChoice::Wgpu));
        assert!(matches!(
            "cuda:x".parse::<DeviceChoice>(),
            Err(DeviceError::Unknown(_))
        ));
        assert!(matches!(
            "tpu".parse::<DeviceChoice>(),
            Err(DeviceError::Unknown(_))
        ));
    }

    #[test]
    fn flex_opens_and_computes() {
        use burn::tensor::Tensor;
        let device = DeviceChoice::Flex.open().unwrap();
        let x = Tensor::<2>::ones([2, 3], &device);
        let s: f32 = x.sum().into_scalar();
        assert_eq!(s, 6.0);
    }

    #[cfg(not(feature = "cuda"))]
    #[test]
    fn missing_backend_names_the_feature() {
        let err = DeviceChoice::Cuda(0).open().unwrap_err();
        assert!(err.to_string().contains("--features cuda"), "{err}");
    }
}
