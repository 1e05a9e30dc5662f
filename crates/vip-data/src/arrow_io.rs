//! Arrow/parquet plumbing in one place: column builders for the writer, readers that turn
//! parquet columns of any of LeRobot's layouts into flat vectors.

use std::collections::HashMap;
use std::fs::File;
use std::path::Path;
use std::sync::Arc;

use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int32Type, Int64Type};
use arrow_array::{
    Array, ArrayRef, BinaryArray, BooleanArray, FixedSizeListArray, Float32Array, Float64Array,
    Int64Array, ListArray, RecordBatch, StringArray, StructArray,
};
use arrow_buffer::OffsetBuffer;
use arrow_schema::{DataType, Field, Fields, Schema};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::metadata::ParquetMetaData;
use parquet::file::properties::WriterProperties;

use crate::error::{DataError, Result};
use crate::info::FeatureSpec;

/// Snappy, as LeRobot (pandas/pyarrow) writes.
pub fn parquet_props() -> WriterProperties {
    WriterProperties::builder().set_compression(Compression::SNAPPY).build()
}

/// Arrow type of a feature in the data parquet (as HF `datasets` lays it out).
pub fn arrow_type(spec: &FeatureSpec) -> std::result::Result<DataType, String> {
    let scalar = match spec.dtype.as_str() {
        "float32" => DataType::Float32,
        "float64" => DataType::Float64,
        "int64" => DataType::Int64,
        "bool" => DataType::Boolean,
        "string" => DataType::Utf8,
        "image" => return Ok(image_struct_type()),
        other => return Err(format!("cannot write features of dtype '{other}'")),
    };
    if spec.shape == [1] {
        Ok(scalar)
    } else if spec.shape.len() == 1 {
        Ok(DataType::FixedSizeList(
            Arc::new(Field::new("item", scalar, true)),
            spec.shape[0] as i32,
        ))
    } else {
        Err(format!("cannot write {}-D features; flatten them to one dimension", spec.shape.len()))
    }
}

fn image_struct_type() -> DataType {
    DataType::Struct(Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ]))
}

/// A float32 column.
pub fn f32_scalar_array(v: &[f32]) -> ArrayRef {
    Arc::new(Float32Array::from(v.to_vec()))
}

/// A float64 column.
pub fn f64_array(v: &[f64]) -> ArrayRef {
    Arc::new(Float64Array::from(v.to_vec()))
}

/// A `fixed_size_list<float32>[dim]` column from `[rows, dim]` values.
pub fn f32_vector_array(v: &[f32], dim: usize) -> ArrayRef {
    let values = Arc::new(Float32Array::from(v.to_vec()));
    Arc::new(FixedSizeListArray::new(
        Arc::new(Field::new("item", DataType::Float32, true)),
        dim as i32,
        values,
        None,
    ))
}

/// An int64 column.
pub fn i64_array(v: &[i64]) -> ArrayRef {
    Arc::new(Int64Array::from(v.to_vec()))
}

/// A bool column.
pub fn bool_array(v: &[bool]) -> ArrayRef {
    Arc::new(BooleanArray::from(v.to_vec()))
}

/// A `list<string>` column.
pub fn string_list_array(rows: &[Vec<String>]) -> ArrayRef {
    let flat: Vec<&str> = rows.iter().flat_map(|r| r.iter().map(String::as_str)).collect();
    let offsets = OffsetBuffer::from_lengths(rows.iter().map(Vec::len));
    Arc::new(ListArray::new(
        Arc::new(Field::new("item", DataType::Utf8, true)),
        offsets,
        Arc::new(StringArray::from(flat)),
        None,
    ))
}

/// `struct<bytes: binary, path: string>` of PNG-encoded frames (`frames` = n * h * w * 3).
pub fn image_struct_array(
    frames: &[u8],
    width: usize,
    height: usize,
    n: usize,
) -> Result<ArrayRef> {
    let frame_bytes = width * height * 3;
    if frames.len() != n * frame_bytes {
        return Err(DataError::Usage(format!(
            "{} image bytes for {n} frames of {width}x{height}",
            frames.len()
        )));
    }
    let mut pngs: Vec<Vec<u8>> = Vec::with_capacity(n);
    for f in frames.chunks_exact(frame_bytes) {
        pngs.push(encode_png(f, width, height));
    }
    let bytes = BinaryArray::from(pngs.iter().map(|p| Some(p.as_slice())).collect::<Vec<_>>());
    let paths = StringArray::from(vec![None::<&str>; n]);
    let DataType::Struct(fields) = image_struct_type() else { unreachable!() };
    Ok(Arc::new(StructArray::new(fields, vec![Arc::new(bytes) as ArrayRef, Arc::new(paths)], None)))
}

/// PNG bytes of an RGB frame.
pub fn encode_png(rgb: &[u8], width: usize, height: usize) -> Vec<u8> {
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, width as u32, height as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_compression(png::Compression::Fast);
        let mut w = enc.write_header().expect("in-memory PNG header");
        w.write_image_data(rgb).expect("in-memory PNG data");
    }
    out
}

/// Decodes a PNG to RGB bytes (grey and RGBA are converted); returns (rgb, width, height).
pub fn decode_png(bytes: &[u8]) -> std::result::Result<(Vec<u8>, usize, usize), String> {
    let mut dec = png::Decoder::new(std::io::Cursor::new(bytes));
    dec.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = dec.read_info().map_err(|e| e.to_string())?;
    let (w, h) = (reader.info().width as usize, reader.info().height as usize);
    let side = crate::info::MAX_CAMERA_SIDE;
    if w > side || h > side {
        // Checked before the frame buffer is allocated from the header's size.
        return Err(format!("a {w}x{h} PNG: image sides are at most {side}"));
    }
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).map_err(|e| e.to_string())?;
    let (w, h) = (info.width as usize, info.height as usize);
    let data = &buf[..info.buffer_size()];
    let rgb = match info.color_type {
        png::ColorType::Rgb => data.to_vec(),
        png::ColorType::Rgba => data.chunks_exact(4).flat_map(|p| [p[0], p[1], p[2]]).collect(),
        png::ColorType::Grayscale => data.iter().flat_map(|&g| [g, g, g]).collect(),
        png::ColorType::GrayscaleAlpha => {
            data.chunks_exact(2).flat_map(|p| [p[0], p[0], p[0]]).collect()
        }
        png::ColorType::Indexed => return Err("indexed PNG after expansion".into()),
    };
    Ok((rgb, w, h))
}

/// Writes named columns to a parquet file, with optional schema metadata.
pub fn write_columns(
    path: &Path,
    cols: Vec<(String, ArrayRef)>,
    metadata: HashMap<String, String>,
) -> Result<()> {
    let fields: Vec<Field> =
        cols.iter().map(|(n, a)| Field::new(n, a.data_type().clone(), true)).collect();
    let schema = Arc::new(Schema::new_with_metadata(fields, metadata));
    let batch = RecordBatch::try_new(schema.clone(), cols.into_iter().map(|(_, a)| a).collect())
        .map_err(|e| DataError::parquet(path, e))?;
    let file = File::create(path).map_err(|e| DataError::io(path, e))?;
    let mut w = ArrowWriter::try_new(file, schema, Some(parquet_props()))
        .map_err(|e| DataError::parquet(path, e))?;
    w.write(&batch).map_err(|e| DataError::parquet(path, e))?;
    let file = w.into_inner().map_err(|e| DataError::parquet(path, e))?;
    file.sync_all().map_err(|e| DataError::io(path, e))
}

/// `meta/tasks.parquet`: columns `task_index` and `task`, with pandas metadata making `task`
/// the index (without it LeRobot returns integers instead of task strings).
pub fn write_tasks_parquet(path: &Path, tasks: &[String]) -> Result<()> {
    let pandas = serde_json::json!({
        "index_columns": ["task"],
        "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": null}
        ],
        "creator": {"library": "vip", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.2.3"
    });
    let mut meta = HashMap::new();
    meta.insert("pandas".to_string(), pandas.to_string());
    let cols = vec![
        ("task_index".to_string(), i64_array(&(0..tasks.len() as i64).collect::<Vec<_>>())),
        ("task".to_string(), Arc::new(StringArray::from(tasks.to_vec())) as ArrayRef),
    ];
    write_columns(path, cols, meta)
}

/// Reads every record batch of a parquet file.
///
/// The parquet reader asserts on some corrupt footers (a negative column offset panicked in
/// `ColumnChunkMetaData::byte_range`, found by tests/fuzz.rs): the footer's column ranges are
/// checked against the file first, and a panic still raised inside the reader becomes this
/// file's error instead of ending the process.
pub fn read_batches(path: &Path) -> Result<(Arc<Schema>, Vec<RecordBatch>)> {
    let read =
        std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| read_batches_checked(path)));
    read.unwrap_or_else(|panic| {
        let why = panic
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| panic.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "no message".into());
        Err(DataError::parquet(path, format!("corrupt data (the parquet reader failed: {why})")))
    })
}

/// Refuses column chunks whose byte range is negative or beyond the file's end.
fn check_footer(path: &Path, meta: &ParquetMetaData, file_len: u64) -> Result<()> {
    for (g, rg) in meta.row_groups().iter().enumerate() {
        for c in rg.columns() {
            let start = c.dictionary_page_offset().unwrap_or(c.data_page_offset());
            let len = c.compressed_size();
            let end = start.checked_add(len);
            let inside = c.data_page_offset() >= 0
                && start >= 0
                && len >= 0
                && end.is_some_and(|e| e as u64 <= file_len);
            if !inside {
                return Err(DataError::parquet(
                    path,
                    format!(
                        "corrupt footer: row group {g}, column '{}' claims bytes {start} + {len} of a {file_len}-byte file",
                        c.column_path()
                    ),
                ));
            }
        }
    }
    Ok(())
}

fn read_batches_checked(path: &Path) -> Result<(Arc<Schema>, Vec<RecordBatch>)> {
    let file = File::open(path).map_err(|e| DataError::io(path, e))?;
    let file_len = file.metadata().map_err(|e| DataError::io(path, e))?.len();
    let builder = ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(|e| DataError::parquet(path, format!("not a readable parquet file ({e})")))?;
    check_footer(path, builder.metadata(), file_len)?;
    let schema = builder.schema().clone();
    let reader = builder.with_batch_size(8192).build().map_err(|e| DataError::parquet(path, e))?;
    let mut batches = Vec::new();
    for b in reader {
        batches.push(b.map_err(|e| DataError::parquet(path, format!("corrupt data ({e})")))?);
    }
    Ok((schema, batches))
}

/// A column read back: numbers as f32 rows of `dim`, integers, flags, strings or images.
#[derive(Debug, Clone, PartialEq)]
pub enum Column {
    /// `[rows, dim]` floats.
    F32 {
        /// Values per row.
        dim: usize,
        /// Row-major values.
        values: Vec<f32>,
    },
    /// Double-precision scalars (kept exact: video timestamps need it).
    F64(Vec<f64>),
    /// Integers.
    I64(Vec<i64>),
    /// Flags.
    Bool(Vec<bool>),
    /// Strings.
    Str(Vec<String>),
    /// Encoded image bytes (PNG/JPEG) per row.
    Image(Vec<Vec<u8>>),
}

impl Column {
    /// Single-precision view of a column read as double precision (frame features).
    pub fn into_f32(self) -> Column {
        match self {
            Column::F64(v) => {
                Column::F32 { dim: 1, values: v.into_iter().map(|x| x as f32).collect() }
            }
            other => other,
        }
    }

    /// Number of rows.
    pub fn len(&self) -> usize {
        match self {
            Column::F32 { dim, values } => values.len() / (*dim).max(1),
            Column::F64(v) => v.len(),
            Column::I64(v) => v.len(),
            Column::Bool(v) => v.len(),
            Column::Str(v) => v.len(),
            Column::Image(v) => v.len(),
        }
    }

    /// No rows.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Appends the rows of `other` (same type and width).
    pub fn append(&mut self, other: Column) -> std::result::Result<(), String> {
        match (self, other) {
            (Column::F32 { dim, values }, Column::F32 { dim: d2, values: v2 }) if *dim == d2 => {
                values.extend(v2)
            }
            (Column::F64(a), Column::F64(b)) => a.extend(b),
            (Column::I64(a), Column::I64(b)) => a.extend(b),
            (Column::Bool(a), Column::Bool(b)) => a.extend(b),
            (Column::Str(a), Column::Str(b)) => a.extend(b),
            (Column::Image(a), Column::Image(b)) => a.extend(b),
            _ => return Err("type or width differs".into()),
        }
        Ok(())
    }
}

/// Converts one arrow column to a [`Column`]; `None` for types vip does not use.
pub fn to_column(a: &dyn Array) -> Option<Column> {
    let f32s = |a: &dyn Array| -> Option<Vec<f32>> {
        match a.data_type() {
            DataType::Float32 => Some(
                a.as_primitive::<Float32Type>().iter().map(|v| v.unwrap_or(f32::NAN)).collect(),
            ),
            DataType::Float64 => Some(
                a.as_primitive::<Float64Type>()
                    .iter()
                    .map(|v| v.map(|x| x as f32).unwrap_or(f32::NAN))
                    .collect(),
            ),
            DataType::Int64 => {
                Some(a.as_primitive::<Int64Type>().iter().map(|v| v.unwrap_or(0) as f32).collect())
            }
            DataType::Int32 => {
                Some(a.as_primitive::<Int32Type>().iter().map(|v| v.unwrap_or(0) as f32).collect())
            }
            _ => None,
        }
    };
    match a.data_type() {
        DataType::Float32 => Some(Column::F32 { dim: 1, values: f32s(a)? }),
        DataType::Float64 => Some(Column::F64(
            a.as_primitive::<Float64Type>().iter().map(|v| v.unwrap_or(f64::NAN)).collect(),
        )),
        DataType::Int64 => Some(Column::I64(
            a.as_primitive::<Int64Type>().iter().map(|v| v.unwrap_or(0)).collect(),
        )),
        DataType::Int32 => Some(Column::I64(
            a.as_primitive::<Int32Type>().iter().map(|v| v.unwrap_or(0) as i64).collect(),
        )),
        DataType::Boolean => {
            Some(Column::Bool(a.as_boolean().iter().map(|v| v.unwrap_or(false)).collect()))
        }
        DataType::Utf8 => Some(Column::Str(
            a.as_string::<i32>().iter().map(|v| v.unwrap_or("").to_string()).collect(),
        )),
        DataType::LargeUtf8 => Some(Column::Str(
            a.as_string::<i64>().iter().map(|v| v.unwrap_or("").to_string()).collect(),
        )),
        DataType::FixedSizeList(_, n) => {
            let l = a.as_fixed_size_list();
            let dim = *n as usize;
            let start = l.offset() * dim;
            let values = f32s(l.values().as_ref())?;
            Some(Column::F32 { dim, values: values[start..start + l.len() * dim].to_vec() })
        }
        DataType::List(_) => {
            let l = a.as_list::<i32>();
            let offsets = l.value_offsets();
            let dim = if l.is_empty() { 0 } else { (offsets[1] - offsets[0]) as usize };
            if offsets.windows(2).any(|w| (w[1] - w[0]) as usize != dim) {
                return None; // ragged lists are not frame vectors
            }
            let values = f32s(l.values().as_ref())?;
            let start = offsets[0] as usize;
            Some(Column::F32 { dim, values: values[start..start + l.len() * dim].to_vec() })
        }
        DataType::Struct(fields) if fields.iter().any(|f| f.name() == "bytes") => {
            let s = a.as_struct();
            let bytes = s.column_by_name("bytes")?;
            let rows: Vec<Vec<u8>> = match bytes.data_type() {
                DataType::Binary => bytes
                    .as_binary::<i32>()
                    .iter()
                    .map(|b| b.unwrap_or_default().to_vec())
                    .collect(),
                DataType::LargeBinary => bytes
                    .as_binary::<i64>()
                    .iter()
                    .map(|b| b.unwrap_or_default().to_vec())
                    .collect(),
                _ => return None,
            };
            Some(Column::Image(rows))
        }
        _ => None,
    }
}

/// Named columns of a parquet file, and the names of those skipped (types vip does not use).
pub type Columns = (Vec<(String, Column)>, Vec<String>);

/// Reads a parquet file into named columns (skipping types vip does not use, listed second).
pub fn read_columns(path: &Path) -> Result<Columns> {
    let (schema, batches) = read_batches(path)?;
    let mut cols: Vec<(String, Option<Column>)> =
        schema.fields().iter().map(|f| (f.name().clone(), None)).collect();
    let mut skipped = Vec::new();
    for batch in &batches {
        for (i, (name, slot)) in cols.iter_mut().enumerate() {
            let Some(c) = to_column(batch.column(i).as_ref()) else {
                if !skipped.contains(name) {
                    skipped.push(name.clone());
                }
                continue;
            };
            match slot {
                None => *slot = Some(c),
                Some(existing) => existing
                    .append(c)
                    .map_err(|e| DataError::parquet(path, format!("column '{name}': {e}")))?,
            }
        }
    }
    let out = cols.into_iter().filter_map(|(n, c)| c.map(|c| (n, c))).collect();
    Ok((out, skipped))
}
