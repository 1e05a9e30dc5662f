//! MessagePack with NumPy arrays, as openpi-client's `msgpack_numpy` writes them.
//!
//! An array is a map `{"__ndarray__": true, "data": <bin>, "dtype": "<f4", "shape": [..]}`;
//! a NumPy scalar is `{"__npgeneric__": true, "data": <number>, "dtype": "<f4"}`. Python's
//! packer writes those four keys as *bin* (they are `bytes` literals there) and its unpacker
//! only recognises them as bin, so [`ndarray_value`] writes bin keys; [`NdArrayRef::parse`]
//! accepts bin or str keys, so clients in other languages can use plain strings.

use rmpv::{Value, ValueRef};

use crate::error::{Result, ServeError};

mod limits;
pub use limits::*;
/// Element types the server reads and writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DType {
    /// `|u1`.
    U8,
    /// `|i1`.
    I8,
    /// `<u2`.
    U16,
    /// `<i2`.
    I16,
    /// `<u4`.
    U32,
    /// `<i4`.
    I32,
    /// `<u8`.
    U64,
    /// `<i8`.
    I64,
    /// `<f4`.
    F32,
    /// `<f8`.
    F64,
}

impl DType {
    /// Parses a NumPy dtype string (`<f4`, `|u1`, `=i8`, or a name such as `float32`).
    /// Big-endian arrays are refused (NumPy writes native order, little-endian on every robot PC).
    pub fn parse(text: &str) -> Result<Self> {
        let body = match text.as_bytes().first() {
            Some(b'<' | b'|' | b'=') => &text[1..],
            Some(b'>') => {
                return Err(ServeError::Request(format!(
                    "big-endian dtype `{text}` is not supported; send native little-endian arrays"
                )))
            }
            _ => text,
        };
        Ok(match body {
            "u1" | "uint8" | "B" => Self::U8,
            "i1" | "int8" | "b" => Self::I8,
            "u2" | "uint16" => Self::U16,
            "i2" | "int16" => Self::I16,
            "u4" | "uint32" => Self::U32,
            "i4" | "int32" => Self::I32,
            "u8" | "uint64" => Self::U64,
            "i8" | "int64" => Self::I64,
            "f4" | "float32" => Self::F32,
            "f8" | "float64" => Self::F64,
            _ => {
                return Err(ServeError::Request(format!(
                    "unsupported dtype `{text}` (use uint8 for images, float32 for the rest)"
                )))
            }
        })
    }

    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            Self::U8 | Self::I8 => 1,
            Self::U16 | Self::I16 => 2,
            Self::U32 | Self::I32 | Self::F32 => 4,
            Self::U64 | Self::I64 | Self::F64 => 8,
        }
    }

    /// The NumPy `dtype.str` of this type.
    pub fn numpy(self) -> &'static str {
        match self {
            Self::U8 => "|u1",
            Self::I8 => "|i1",
            Self::U16 => "<u2",
            Self::I16 => "<i2",
            Self::U32 => "<u4",
            Self::I32 => "<i4",
            Self::U64 => "<u8",
            Self::I64 => "<i8",
            Self::F32 => "<f4",
            Self::F64 => "<f8",
        }
    }

    /// The NumPy name of this type (`uint8`, `float32`, …), as the metadata spells it.
    pub fn name(self) -> &'static str {
        match self {
            Self::U8 => "uint8",
            Self::I8 => "int8",
            Self::U16 => "uint16",
            Self::I16 => "int16",
            Self::U32 => "uint32",
            Self::I32 => "int32",
            Self::U64 => "uint64",
            Self::I64 => "int64",
            Self::F32 => "float32",
            Self::F64 => "float64",
        }
    }
}

/// A borrowed n-dimensional array from a decoded message.
#[derive(Debug, Clone, Copy)]
pub struct NdArrayRef<'a> {
    /// Element type.
    pub dtype: DType,
    /// Raw little-endian bytes, C order, `shape.product() * dtype.size()` long.
    pub data: &'a [u8],
    shape: [usize; 4],
    ndim: usize,
}

impl<'a> NdArrayRef<'a> {
    /// The array's shape.
    pub fn shape(&self) -> &[usize] {
        &self.shape[..self.ndim]
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        self.shape().iter().product()
    }

    /// Whether the array has no element.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Reads a msgpack-numpy array map; `Ok(None)` when `value` is not one (a plain value).
    /// Arrays of more than 4 dimensions are refused (no input needs them).
    pub fn parse(value: &ValueRef<'a>) -> Result<Option<Self>> {
        let ValueRef::Map(entries) = value else { return Ok(None) };
        if !entries.iter().any(|(k, _)| key_is(k, "__ndarray__")) {
            return Ok(None);
        }
        let field = |name: &str| entries.iter().find(|(k, _)| key_is(k, name)).map(|(_, v)| v);
        let bad = |what: &str| ServeError::Request(format!("malformed ndarray: {what}"));
        let data = match field("data") {
            Some(ValueRef::Binary(b)) => *b,
            _ => return Err(bad("`data` must be bytes")),
        };
        let dtype = match field("dtype") {
            Some(v) => DType::parse(text_of(v).ok_or_else(|| bad("`dtype` must be a string"))?)?,
            None => return Err(bad("no `dtype`")),
        };
        let dims = match field("shape") {
            Some(ValueRef::Array(items)) => items,
            _ => return Err(bad("`shape` must be a list of sizes")),
        };
        if dims.len() > 4 {
            return Err(bad(&format!("{} dimensions (at most 4)", dims.len())));
        }
        let mut shape = [0usize; 4];
        let mut count = 1usize;
        for (i, d) in dims.iter().enumerate() {
            let n = d
                .as_u64()
                .and_then(|n| usize::try_from(n).ok())
                .ok_or_else(|| bad("sizes must be non-negative integers"))?;
            shape[i] = n;
            count = count.checked_mul(n).ok_or_else(|| bad("shape too large"))?;
        }
        let bytes = count.checked_mul(dtype.size()).ok_or_else(|| bad("shape too large"))?;
        if bytes != data.len() {
            return Err(bad(&format!(
                "shape {:?} of {} needs {bytes} bytes, `data` has {}",
                &shape[..dims.len()],
                dtype.name(),
                data.len()
            )));
        }
        Ok(Some(Self { dtype, data, shape, ndim: dims.len() }))
    }

    /// The elements as f32 (any numeric dtype; 64-bit values are rounded).
    pub fn to_f32(&self) -> Vec<f32> {
        let d = self.data;
        macro_rules! conv {
            ($t:ty, $n:expr) => {
                d.chunks_exact($n)
                    .map(|c| <$t>::from_le_bytes(c.try_into().expect("chunk size")) as f32)
                    .collect()
            };
        }
        match self.dtype {
            DType::U8 => d.iter().map(|&v| v as f32).collect(),
            DType::I8 => d.iter().map(|&v| v as i8 as f32).collect(),
            DType::U16 => conv!(u16, 2),
            DType::I16 => conv!(i16, 2),
            DType::U32 => conv!(u32, 4),
            DType::I32 => conv!(i32, 4),
            DType::U64 => conv!(u64, 8),
            DType::I64 => conv!(i64, 8),
            DType::F32 => conv!(f32, 4),
            DType::F64 => conv!(f64, 8),
        }
    }
}

/// Whether a map key is `name`, as str or bin.
pub fn key_is(key: &ValueRef, name: &str) -> bool {
    text_of(key) == Some(name)
}

/// A str value, or a bin value holding UTF-8 (Python's `bytes` keys).
pub fn text_of<'b>(value: &'b ValueRef) -> Option<&'b str> {
    match value {
        ValueRef::String(s) => s.as_str(),
        ValueRef::Binary(b) => std::str::from_utf8(b).ok(),
        _ => None,
    }
}

/// A numeric array from a message value: a msgpack-numpy array, a NumPy scalar, a plain
/// number, or a (nested, rectangular) list of numbers. Returns the values as f32 and the shape.
pub fn numbers(value: &ValueRef, what: &str) -> Result<(Vec<f32>, Vec<usize>)> {
    numbers_at_most(value, what, usize::MAX)
}

/// [`numbers`], refusing more than `max` values before converting them (a uint8 array
/// becomes four times its size as f32).
pub fn numbers_at_most(value: &ValueRef, what: &str, max: usize) -> Result<(Vec<f32>, Vec<usize>)> {
    let too_many = |n: usize| {
        ServeError::Request(format!("{what}: {n} values, more than the {max} it can hold"))
    };
    if let Some(array) = NdArrayRef::parse(value)? {
        if array.len() > max {
            return Err(too_many(array.len()));
        }
        return Ok((array.to_f32(), array.shape().to_vec()));
    }
    if let ValueRef::Map(entries) = value {
        if entries.iter().any(|(k, _)| key_is(k, "__npgeneric__")) {
            let data = entries.iter().find(|(k, _)| key_is(k, "data")).map(|(_, v)| v);
            return match data.and_then(scalar) {
                Some(v) => Ok((vec![v], vec![])),
                None => Err(ServeError::Request(format!("{what}: malformed NumPy scalar"))),
            };
        }
    }
    let mut out = Vec::new();
    let mut shape = Vec::new();
    flatten(value, 0, &mut out, &mut shape, what)?;
    if out.len() > max {
        return Err(too_many(out.len()));
    }
    Ok((out, shape))
}

/// A number value (int or float) as f64.
pub fn number(value: &ValueRef) -> Option<f64> {
    match value {
        ValueRef::F32(v) => Some(*v as f64),
        ValueRef::F64(v) => Some(*v),
        ValueRef::Integer(i) => i.as_f64(),
        _ => None,
    }
}

/// The entries of a map value.
pub fn entries<'v, 'a>(value: &'v ValueRef<'a>) -> Option<&'v [(ValueRef<'a>, ValueRef<'a>)]> {
    match value {
        ValueRef::Map(e) => Some(e),
        _ => None,
    }
}

fn scalar(value: &ValueRef) -> Option<f32> {
    match value {
        ValueRef::F32(v) => Some(*v),
        ValueRef::F64(v) => Some(*v as f32),
        ValueRef::Integer(i) => i.as_f64().map(|v| v as f32),
        ValueRef::Boolean(b) => Some(*b as u8 as f32),
        _ => None,
    }
}

fn flatten(
    value: &ValueRef,
    depth: usize,
    out: &mut Vec<f32>,
    shape: &mut Vec<usize>,
    what: &str,
) -> Result<()> {
    let not_numeric = || {
        ServeError::Request(format!(
            "{what}: expected numbers (a NumPy array or a list of numbers)"
        ))
    };
    match value {
        ValueRef::Array(items) => {
            if depth >= 4 {
                return Err(ServeError::Request(format!("{what}: nested deeper than 4 levels")));
            }
            match shape.get(depth) {
                None if shape.len() == depth => shape.push(items.len()),
                Some(&n) if n == items.len() => {}
                _ => return Err(ServeError::Request(format!("{what}: ragged nested list"))),
            }
            for item in items {
                flatten(item, depth + 1, out, shape, what)?;
            }
            Ok(())
        }
        other => {
            if depth != shape.len() {
                return Err(ServeError::Request(format!("{what}: ragged nested list")));
            }
            out.push(scalar(other).ok_or_else(not_numeric)?);
            Ok(())
        }
    }
}

/// Decodes one message of any layout ([`DecodeLimits::GENERIC`]): exactly one MessagePack
/// value, nothing after it.
pub fn decode(bytes: &[u8]) -> Result<ValueRef<'_>> {
    decode_with(bytes, &DecodeLimits::GENERIC)
}

/// Decodes one message within `limits`: the bytes are [scanned](scan) first, so a message
/// beyond them is refused before anything is allocated.
pub fn decode_with<'a>(bytes: &'a [u8], limits: &DecodeLimits) -> Result<ValueRef<'a>> {
    let end = scan(bytes, limits)?;
    if end != bytes.len() {
        return Err(ServeError::Request(format!(
            "{} stray bytes after the MessagePack value",
            bytes.len() - end
        )));
    }
    let mut rest = bytes;
    // rmpv counts a level for each value read and one more for each container, str and bin
    // (its guard of its own recursion): real nesting `d` takes about `2 d + 3` of its levels.
    let rmpv_depth = 2 * limits.max_depth.min(MAX_DEPTH) + 4;
    rmpv::decode::read_value_ref_with_max_depth(&mut rest, rmpv_depth)
        .map_err(|e| ServeError::Request(format!("not a MessagePack message: {e}")))
}

/// Encodes a value.
pub fn encode(value: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, value).expect("writing to a Vec cannot fail");
    out
}

/// A msgpack-numpy array map, with the bin keys Python's `msgpack_numpy.unpackb` expects.
pub fn ndarray_value(dtype: DType, shape: &[usize], data: Vec<u8>) -> Value {
    Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(data)),
        (Value::Binary(b"dtype".to_vec()), Value::from(dtype.numpy())),
        (
            Value::Binary(b"shape".to_vec()),
            Value::Array(shape.iter().map(|&n| Value::from(n as u64)).collect()),
        ),
    ])
}

/// A float32 array value.
pub fn f32_array(shape: &[usize], values: &[f32]) -> Value {
    ndarray_value(DType::F32, shape, values.iter().flat_map(|v| v.to_le_bytes()).collect())
}

/// A uint8 array value.
pub fn u8_array(shape: &[usize], values: &[u8]) -> Value {
    ndarray_value(DType::U8, shape, values.to_vec())
}

/// A map with string keys.
pub fn map(entries: Vec<(&str, Value)>) -> Value {
    Value::Map(entries.into_iter().map(|(k, v)| (Value::from(k), v)).collect())
}

/// The value under string key `name` of a map value.
pub fn get<'v, 'a>(value: &'v ValueRef<'a>, name: &str) -> Option<&'v ValueRef<'a>> {
    match value {
        ValueRef::Map(entries) => entries.iter().find(|(k, _)| key_is(k, name)).map(|(_, v)| v),
        _ => None,
    }
}

/// A JSON value as a MessagePack value (maps keep their string keys).
pub fn from_json(value: &serde_json::Value) -> Value {
    match value {
        serde_json::Value::Null => Value::Nil,
        serde_json::Value::Bool(b) => Value::Boolean(*b),
        serde_json::Value::Number(n) => match (n.as_u64(), n.as_i64()) {
            (Some(u), _) => Value::from(u),
            (None, Some(i)) => Value::from(i),
            _ => Value::F64(n.as_f64().unwrap_or(f64::NAN)),
        },
        serde_json::Value::String(s) => Value::from(s.as_str()),
        serde_json::Value::Array(items) => Value::Array(items.iter().map(from_json).collect()),
        serde_json::Value::Object(fields) => Value::Map(
            fields.iter().map(|(k, v)| (Value::from(k.as_str()), from_json(v))).collect(),
        ),
    }
}

/// A MessagePack value as JSON (bin becomes a list of bytes; non-string keys are refused).
pub fn to_json(value: &ValueRef) -> Result<serde_json::Value> {
    Ok(match value {
        ValueRef::Nil => serde_json::Value::Null,
        ValueRef::Boolean(b) => serde_json::Value::Bool(*b),
        ValueRef::Integer(i) => match (i.as_u64(), i.as_i64()) {
            (Some(u), _) => u.into(),
            (None, Some(v)) => v.into(),
            _ => serde_json::Value::Null,
        },
        ValueRef::F32(v) => {
            serde_json::Number::from_f64(*v as f64).map_or(serde_json::Value::Null, Into::into)
        }
        ValueRef::F64(v) => {
            serde_json::Number::from_f64(*v).map_or(serde_json::Value::Null, Into::into)
        }
        ValueRef::String(s) => {
            serde_json::Value::String(s.as_str().unwrap_or_default().to_string())
        }
        ValueRef::Binary(b) => serde_json::Value::Array(b.iter().map(|&v| v.into()).collect()),
        ValueRef::Array(items) => {
            serde_json::Value::Array(items.iter().map(to_json).collect::<Result<_>>()?)
        }
        ValueRef::Map(entries) => {
            let mut fields = serde_json::Map::new();
            for (k, v) in entries {
                let key = text_of(k)
                    .ok_or_else(|| ServeError::Protocol("a map key is not a string".into()))?;
                fields.insert(key.to_string(), to_json(v)?);
            }
            serde_json::Value::Object(fields)
        }
        ValueRef::Ext(..) => {
            return Err(ServeError::Protocol("unexpected MessagePack extension value".into()))
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use vip_nn::checkpoint::DataSpec;
    use vip_nn::policy::PolicyIo;

    #[test]
    fn arrays_round_trip_and_sizes_are_checked() {
        let bytes = encode(&f32_array(&[2, 2], &[1.0, -2.0, 3.5, 4.0]));
        let value = decode(&bytes).unwrap();
        let array = NdArrayRef::parse(&value).unwrap().unwrap();
        assert_eq!(array.shape(), &[2, 2]);
        assert_eq!(array.to_f32(), vec![1.0, -2.0, 3.5, 4.0]);
        // 3 elements declared, 4 present.
        let wrong = ndarray_value(DType::F32, &[3], vec![0; 16]);
        let bytes = encode(&wrong);
        assert!(NdArrayRef::parse(&decode(&bytes).unwrap()).is_err());
        // Trailing garbage is refused.
        let mut bytes = encode(&Value::from(1));
        bytes.push(0);
        assert!(decode(&bytes).is_err());
    }

    #[test]
    fn the_scan_refuses_what_no_observation_holds_before_decoding() {
        let cameras = vec!["observation.images.front".into(), "observation.images.hand".into()];
        let spec = DataSpec::crop(cameras, 30.0);
        let io = PolicyIo::tiny();
        let limits = DecodeLimits::observation(&io, &spec);
        // An array of a million nils: each byte would become a ValueRef of tens of bytes.
        let mut nils = vec![0xdd, 0x00, 0x0f, 0xff, 0xff];
        nils.resize(5 + (1 << 20) - 1, 0xc0);
        let err = decode_with(&nils, &limits).unwrap_err().to_string();
        assert!(err.contains("array of 1048575 items"), "{err}");
        assert!(decode(&nils).is_ok(), "the generic limits take a million values");
        nils[2] = 0x20;
        assert!(decode(&nils).unwrap_err().to_string().contains("not a MessagePack message"));
        // A header that claims more items than there are bytes left is a truncated message.
        let err = decode_with(&[0xdf, 0xff, 0xff, 0xff, 0xff, 0xc0], &limits).unwrap_err();
        assert!(err.to_string().contains("not a MessagePack message"), "{err}");
        // Too deep, too long a string, an extension value.
        let deep = encode(&(0..6).fold(Value::Nil, |v, _| Value::Array(vec![v])));
        assert!(decode_with(&deep, &limits).unwrap_err().to_string().contains("nested deeper"));
        let long = encode(&Value::from("x".repeat(200)));
        assert!(decode_with(&long, &limits).unwrap_err().to_string().contains("string of 200"));
        let ext = encode(&Value::Ext(1, vec![0; 4]));
        assert!(decode_with(&ext, &limits).unwrap_err().to_string().contains("extension"));
        assert!(decode(&ext).is_ok());
        // Many small values in total, each container within bounds.
        let many = encode(&Value::Array(vec![Value::Array(vec![Value::Nil; 30]); 30]));
        assert!(decode_with(&many, &limits).unwrap_err().to_string().contains("values"));
    }

    #[test]
    fn the_scan_agrees_with_the_decoder_on_valid_messages() {
        let value = map(vec![
            ("a", f32_array(&[2, 2], &[1.0, 2.0, 3.0, 4.0])),
            ("b", Value::Array(vec![Value::F64(1.5), Value::from(-3), Value::from(70000u64)])),
            ("c", Value::Ext(3, vec![1, 2, 3])),
            ("d", Value::from("é")),
            ("e", Value::Map(vec![(Value::Nil, Value::Boolean(false))])),
        ]);
        let bytes = encode(&value);
        assert_eq!(scan(&bytes, &DecodeLimits::GENERIC).unwrap(), bytes.len());
        assert_eq!(decode(&bytes).unwrap().to_owned(), value);
    }

    #[test]
    fn lists_and_scalars_are_numbers() {
        let list = Value::Array(vec![
            Value::Array(vec![1.into(), 2.into()]),
            Value::Array(vec![Value::F64(3.5), 4.into()]),
        ]);
        let bytes = encode(&list);
        assert_eq!(
            numbers(&decode(&bytes).unwrap(), "x").unwrap(),
            (vec![1.0, 2.0, 3.5, 4.0], vec![2, 2])
        );
        let ragged = encode(&Value::Array(vec![Value::Array(vec![1.into()]), 2.into()]));
        assert!(numbers(&decode(&ragged).unwrap(), "x").is_err());
        assert_eq!(DType::parse("<f8").unwrap(), DType::F64);
        assert!(DType::parse(">f4").is_err() && DType::parse("<c8").is_err());
    }
}
