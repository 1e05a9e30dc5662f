//! A burn module's parameters as PyTorch-named tensors, both ways: the shapes it expects,
//! checking a file against them, copying tensors in and reading them out.

use std::collections::BTreeMap;

use burn::module::Module;
use burn::prelude::*;
use burn::store::{bridge, BurnToPyTorchAdapter, ModuleSnapshot, PyTorchToBurnAdapter};

use super::files::{RawTensor, TensorMap};
use crate::error::{NnError, Result};

/// Expected tensors of a module, PyTorch names and `[out, in]` shapes, read from the
/// parameters' declared shapes: the weights of a freshly built module (burn initialises them
/// lazily) are not allocated by this, so a file can be checked against a model before the
/// model exists in memory.
pub fn module_tensor_shapes<M: Module>(module: &M) -> BTreeMap<String, Vec<usize>> {
    let mut visitor = ShapeVisitor::default();
    module.visit(&mut visitor);
    visitor.shapes
}

/// Walks a module like burn-store's collector (enum variants left out of the path, the
/// PyTorch adapter applied), but takes each parameter's lazy shape instead of its value.
#[derive(Default)]
struct ShapeVisitor {
    path: Vec<String>,
    containers: Vec<String>,
    shapes: BTreeMap<String, Vec<usize>>,
}

impl ShapeVisitor {
    fn record(&mut self, path: String, shape: burn::tensor::Shape) {
        use burn::store::{burn_pack, ModuleAdapter, ModuleContext};
        let never = || Err(burn_pack::Error::ValidationError("shape only".into()));
        let t = bridge::deferred(path, burn::tensor::DType::F32, shape, None, never);
        let t = BurnToPyTorchAdapter.adapt(t, ModuleContext::new(&self.containers));
        self.shapes.insert(t.name.clone(), t.shape.iter().copied().collect());
    }
}

impl burn::module::ModuleVisitor for ShapeVisitor {
    fn enter_module(&mut self, name: &str, container_type: &str) {
        self.containers.push(container_type.to_string());
        if !container_type.starts_with("Enum:") {
            self.path.push(name.to_string());
        }
    }

    fn exit_module(&mut self, _name: &str, container_type: &str) {
        self.containers.pop();
        if !container_type.starts_with("Enum:") {
            self.path.pop();
        }
    }

    fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D>>) {
        self.record(self.path.join("."), param.lazy_shape());
    }

    fn visit_int<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D, Int>>) {
        self.record(self.path.join("."), param.lazy_shape());
    }

    fn visit_bool<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D, Bool>>) {
        self.record(self.path.join("."), param.lazy_shape());
    }

    fn visit_float_with_path<const D: usize>(
        &mut self,
        path: &[String],
        _id: burn::module::ParamId,
        tensor: &Tensor<D>,
    ) {
        self.record(path.join("."), tensor.shape());
    }
}

/// Checks tensor names and shapes against what a module expects (sorted by name, so the
/// first mismatch named is always the same): every expected tensor present with its exact
/// shape and, with `strict`, nothing else.
pub fn check_tensor_shapes(
    expected: &BTreeMap<String, Vec<usize>>,
    found: &BTreeMap<String, Vec<usize>>,
    format: &str,
    strict: bool,
) -> Result<()> {
    for (key, shape) in expected {
        match found.get(key) {
            None => {
                return Err(NnError::MissingKey { key: key.clone(), format: format.to_string() })
            }
            Some(s) if s != shape => {
                return Err(NnError::ShapeMismatch {
                    key: key.clone(),
                    expected: shape.clone(),
                    found: s.clone(),
                });
            }
            Some(_) => {}
        }
    }
    if strict {
        if let Some(extra) = found.keys().find(|k| !expected.contains_key(*k)) {
            return Err(NnError::Format(format!(
                "checkpoint tensor `{extra}` ({format}) has no place in the model; wrong model size or format?"
            )));
        }
    }
    Ok(())
}

/// Copies `map` (PyTorch names and layouts) into `module`'s parameters. Every parameter must
/// be present with its exact shape; a missing one or a wrong shape is an error naming the key.
/// With `strict`, a tensor in `map` that the module lacks is an error too.
pub fn apply_tensors<M: Module>(
    mut module: M,
    map: &TensorMap,
    format: &str,
    strict: bool,
) -> Result<M> {
    let expected = module_tensor_shapes(&module);
    let found = map.iter().map(|(k, t)| (k.clone(), t.shape.clone())).collect();
    check_tensor_shapes(&expected, &found, format, strict)?;
    if let Some((key, t)) =
        map.iter().find(|(_, t)| t.data.len() != t.shape.iter().product::<usize>())
    {
        return Err(NnError::Format(format!(
            "tensor `{key}` holds {} values, its shape {:?} needs {}",
            t.data.len(),
            t.shape,
            t.shape.iter().product::<usize>()
        )));
    }
    let tensors = expected
        .keys()
        .map(|key| {
            let t = &map[key];
            bridge::from_data(TensorData::new(t.data.clone(), t.shape.clone()), key.clone(), None)
        })
        .collect();
    let result = module.apply(tensors, None, Some(Box::new(PyTorchToBurnAdapter)), true);
    if let Some(err) = result.errors.first() {
        return Err(NnError::Format(format!("loading weights: {err}")));
    }
    if let Some((missing, _)) = result.missing.first() {
        return Err(NnError::MissingKey { key: missing.clone(), format: format.to_string() });
    }
    Ok(module)
}

/// The module's parameters as PyTorch-named, PyTorch-laid-out f32 tensors.
pub fn module_tensors<M: Module>(module: &M) -> Result<TensorMap> {
    let mut out = TensorMap::new();
    for t in module.collect(None, Some(Box::new(BurnToPyTorchAdapter)), true) {
        let name = t.name.clone();
        let data =
            bridge::into_data(t).map_err(|e| NnError::Format(format!("reading `{name}`: {e}")))?;
        let shape = data.shape().to_vec();
        let data = data
            .convert::<f32>()
            .try_into_vec::<f32>()
            .map_err(|e| NnError::Format(format!("reading `{name}`: {e:?}")))?;
        out.insert(name, RawTensor { shape, data });
    }
    Ok(out)
}

/// How far two models' tensors are apart: over every tensor of `a`, the largest |a − b| divided
/// by the largest |b| of that tensor (at least 1e-6), and the tensor where it is largest. The
/// measure parity checks use (a training step on two devices, a split step against one).
pub fn max_relative_difference(a: &TensorMap, b: &TensorMap) -> Result<(f32, String)> {
    let mut worst = (0.0f32, String::new());
    for (name, x) in a {
        let y = b.get(name).filter(|y| y.shape == x.shape).ok_or_else(|| {
            NnError::Format(format!("`{name}` {:?} has no match in the other model", x.shape))
        })?;
        let scale = y.data.iter().fold(1e-6f32, |m, v| m.max(v.abs()));
        let diff = x.data.iter().zip(&y.data).fold(0.0f32, |m, (p, q)| {
            let d = (p - q).abs();
            if d.is_nan() {
                f32::INFINITY // a NaN on either side is as far apart as can be
            } else {
                m.max(d)
            }
        });
        if diff / scale >= worst.0 {
            worst = (diff / scale, name.clone());
        }
    }
    Ok(worst)
}
