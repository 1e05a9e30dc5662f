//! Where a model runs: the one `--device` spelling (`cpu`, `wgpu[:N]`, `cuda[:N]`) and the burn
//! device it names.
//!
//! Every backend is burn's dispatch backend, so a model, a batch and a checkpoint do not depend on
//! the device: a checkpoint written on one loads on any other, and a run resumes on another.
//! `cpu` is burn's `flex` backend and is always built in; `wgpu` and `cuda` are compiled in by the
//! crate features of the same names (`cargo build --release -p vip --features wgpu`), and naming
//! one a binary lacks is a one-line error that says how to build it.

use std::fmt;
use std::str::FromStr;

use burn::prelude::Device;
use serde::{Deserialize, Serialize};

use crate::{NnError, Result};

/// A device a model can run on. Spelled `cpu`, `wgpu`, `wgpu:N`, `cuda` or `cuda:N`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum DeviceSpec {
    /// burn's `flex` CPU backend (the threads of the machine).
    #[default]
    Cpu,
    /// A wgpu adapter: `None` is wgpu's own pick (the most powerful adapter; on a machine without a
    /// GPU, a software adapter such as Mesa's lavapipe), `Some(n)` the n-th discrete GPU.
    Wgpu(Option<usize>),
    /// The n-th CUDA device.
    Cuda(usize),
}

/// The names accepted by [`DeviceSpec::from_str`], for help texts and errors.
pub const DEVICE_NAMES: &str = "cpu, wgpu, wgpu:N, cuda, cuda:N";

impl DeviceSpec {
    /// Whether this binary has the backend compiled in.
    pub fn is_built(self) -> bool {
        match self {
            Self::Cpu => true,
            Self::Wgpu(_) => cfg!(feature = "wgpu"),
            Self::Cuda(_) => cfg!(feature = "cuda"),
        }
    }

    /// The burn device, or a one-line error when the backend is not compiled in. Creating the
    /// device is lazy: a wgpu or CUDA adapter is opened by the first tensor put on it.
    pub fn device(self) -> Result<Device> {
        if !self.is_built() {
            let feature = match self {
                Self::Wgpu(_) => "wgpu",
                _ => "cuda",
            };
            return Err(NnError::Device(format!(
                "--device {self}: this vip was built without the `{feature}` backend; rebuild with \
                 `cargo build --release -p vip --features {feature}` (see the README, *Devices*)"
            )));
        }
        Ok(self.build())
    }

    #[cfg(feature = "wgpu")]
    fn wgpu_device(index: Option<usize>) -> Device {
        use burn::tensor::DeviceKind;
        Device::wgpu(index.map_or(DeviceKind::DefaultDevice, DeviceKind::DiscreteGpu))
    }

    fn build(self) -> Device {
        match self {
            Self::Cpu => Device::flex(),
            #[cfg(feature = "wgpu")]
            Self::Wgpu(index) => Self::wgpu_device(index),
            #[cfg(feature = "cuda")]
            Self::Cuda(index) => Device::cuda(index),
            #[allow(unreachable_patterns)]
            _ => unreachable!("device() checks is_built() first"),
        }
    }
}

impl fmt::Display for DeviceSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Cpu => write!(f, "cpu"),
            Self::Wgpu(None) => write!(f, "wgpu"),
            Self::Wgpu(Some(n)) => write!(f, "wgpu:{n}"),
            Self::Cuda(n) => write!(f, "cuda:{n}"),
        }
    }
}

impl FromStr for DeviceSpec {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let bad = || format!("unknown device `{s}` (expected one of: {DEVICE_NAMES})");
        let (name, index) = match s.split_once(':') {
            Some((name, n)) => (name, Some(n.parse::<usize>().map_err(|_| bad())?)),
            None => (s, None),
        };
        match name.to_ascii_lowercase().as_str() {
            "cpu" | "flex" if index.is_none() => Ok(Self::Cpu),
            "wgpu" => Ok(Self::Wgpu(index)),
            "cuda" => Ok(Self::Cuda(index.unwrap_or(0))),
            _ => Err(bad()),
        }
    }
}

impl TryFrom<String> for DeviceSpec {
    type Error = String;
    fn try_from(s: String) -> std::result::Result<Self, String> {
        s.parse()
    }
}

impl From<DeviceSpec> for String {
    fn from(d: DeviceSpec) -> String {
        d.to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spellings_round_trip() {
        for s in ["cpu", "wgpu", "wgpu:1", "cuda:0", "cuda:3"] {
            assert_eq!(s.parse::<DeviceSpec>().unwrap().to_string(), s);
        }
        assert_eq!("flex".parse::<DeviceSpec>(), Ok(DeviceSpec::Cpu));
        assert_eq!("cuda".parse::<DeviceSpec>(), Ok(DeviceSpec::Cuda(0)));
        assert_eq!("WGPU".parse::<DeviceSpec>(), Ok(DeviceSpec::Wgpu(None)));
        for bad in ["gpu", "cpu:0", "wgpu:x", "cuda:-1", ""] {
            let e = bad.parse::<DeviceSpec>().unwrap_err();
            assert!(e.contains(DEVICE_NAMES), "{bad}: {e}");
        }
        let json = serde_json::to_string(&DeviceSpec::Wgpu(Some(2))).unwrap();
        assert_eq!(json, "\"wgpu:2\"");
        assert_eq!(serde_json::from_str::<DeviceSpec>(&json).unwrap(), DeviceSpec::Wgpu(Some(2)));
        assert!(serde_json::from_str::<DeviceSpec>("\"tpu\"").is_err());
    }

    #[test]
    fn a_backend_not_built_in_is_a_one_line_error() {
        assert!(DeviceSpec::Cpu.device().is_ok());
        if !cfg!(feature = "cuda") {
            let e = DeviceSpec::Cuda(0).device().unwrap_err().to_string();
            assert!(e.contains("--features cuda") && !e.contains('\n'), "{e}");
        }
    }
}
