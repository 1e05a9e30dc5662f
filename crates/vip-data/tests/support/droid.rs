//! A DROID-shaped dataset for tests (vip-data's and the viewer's): three AV1 cameras, DROID's
//! features, three episodes of 8, 9 and 10 frames, the middle one a failure.

use std::collections::BTreeMap;
use std::path::Path;

use vip_data::droid::{droid_features, DROID_CAMERAS, DROID_FPS, SUCCESS_FLAG};
use vip_data::info::FeatureSpec;
use vip_data::media::VideoCodec;
use vip_data::{ColumnData, DatasetWriter, EpisodeRecord, Storage, WriterOptions};

/// Writes it at `root` with `h`x`w` cameras. Episode k: task "task k"; state and action
/// `t + k` (action `+ 0.5`) in every dimension at frame t; every pixel of frame t `40 k + 4 t`.
pub fn write_droid_shaped(root: &Path, h: usize, w: usize) {
    let mut features = droid_features(h, w);
    for c in DROID_CAMERAS {
        features.insert(c, FeatureSpec::image(h, w));
    }
    let mut writer = DatasetWriter::create(
        root,
        WriterOptions::new(DROID_FPS, "Franka", features, Storage::Video(VideoCodec::Av1)),
    )
    .unwrap();
    for (k, success) in [true, false, true].into_iter().enumerate() {
        let len = 8 + k;
        let ramp = |offset: f32| -> Vec<f32> {
            (0..len * 8).map(|i| (i / 8 + k) as f32 + offset).collect()
        };
        let mut columns = BTreeMap::new();
        columns.insert("observation.state".into(), ColumnData::F32(ramp(0.0)));
        columns.insert(
            "observation.state.cartesian_position".into(),
            ColumnData::F32(vec![0.5; len * 6]),
        );
        columns.insert("action".into(), ColumnData::F32(ramp(0.5)));
        columns.insert(SUCCESS_FLAG.into(), ColumnData::Bool(vec![success; len]));
        columns
            .insert("language_instruction".into(), ColumnData::Str(vec![format!("task {k}"); len]));
        let frames: Vec<u8> =
            (0..len).flat_map(|t| vec![(40 * k + 4 * t) as u8; h * w * 3]).collect();
        let cameras = DROID_CAMERAS.iter().map(|c| (c.to_string(), frames.clone())).collect();
        writer
            .add_episode(&EpisodeRecord {
                task: format!("task {k}"),
                length: len,
                columns,
                cameras,
            })
            .unwrap();
    }
    writer.finish().unwrap();
}
