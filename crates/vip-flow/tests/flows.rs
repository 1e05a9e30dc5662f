//! KLT accuracy on a known shift and under occlusion, the usable/unusable rule, the
//! simulator's exact flows (evaluation tasks unchanged, `pretrain_mix` scenes replayed), and
//! the sidecar (resume, shards, settings mismatch).

use std::sync::Arc;

use rand::{Rng, SeedableRng};
use vip_collect::collect::{collect, CollectConfig};
use vip_data::frames::FrameStore;
use vip_data::{LeRobotDataset, Storage};
use vip_flow::extract::{extract_clip, grid_queries, sample_frames, FlowConfig};
use vip_flow::klt::KltTracker;
use vip_flow::sim::SimTracker;
use vip_flow::store::{extract_dataset, ExtractPlan, FlowSidecar};
use vip_flow::tracker::{clip_images, Clip, Query, Tracker};
use vip_sim::camera::{CameraRig, RenderOptions};
use vip_sim::env::TabletopEnv;
use vip_sim::expert::Expert;
use vip_sim::scene::BoxColor;
use vip_sim::task::TaskKind;

const W: usize = 128;
const H: usize = 96;

/// A smooth random texture (sum of blurred noise at two scales), sampled with a shift.
struct Texture {
    size: usize,
    values: Vec<f32>,
}

impl Texture {
    fn new(seed: u64) -> Self {
        let size = 256;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let noise: Vec<f32> = (0..size * size).map(|_| rng.gen_range(0.0..255.0)).collect();
        let mut values = vec![0.0; size * size];
        let r = 2i64;
        for y in 0..size as i64 {
            for x in 0..size as i64 {
                let mut s = 0.0;
                let mut n = 0.0;
                for dy in -r..=r {
                    for dx in -r..=r {
                        let (xx, yy) =
                            ((x + dx).rem_euclid(size as i64), (y + dy).rem_euclid(size as i64));
                        s += noise[(yy * size as i64 + xx) as usize];
                        n += 1.0;
                    }
                }
                values[(y * size as i64 + x) as usize] = s / n;
            }
        }
        // stretch contrast
        let (lo, hi) = values.iter().fold((f32::MAX, f32::MIN), |(a, b), &v| (a.min(v), b.max(v)));
        for v in &mut values {
            *v = (*v - lo) / (hi - lo) * 255.0;
        }
        Self { size, values }
    }

    fn at(&self, x: f32, y: f32) -> f32 {
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = (x - x0, y - y0);
        let s = self.size as i64;
        let p = |xx: i64, yy: i64| self.values[(yy.rem_euclid(s) * s + xx.rem_euclid(s)) as usize];
        let (x0, y0) = (x0 as i64, y0 as i64);
        p(x0, y0) * (1.0 - fx) * (1.0 - fy)
            + p(x0 + 1, y0) * fx * (1.0 - fy)
            + p(x0, y0 + 1) * (1.0 - fx) * fy
            + p(x0 + 1, y0 + 1) * fx * fy
    }

    /// Frame whose pixel (x, y) shows texture point (x - shift.0, y - shift.1); `occluder` is a
    /// flat grey rectangle (x0, y0, x1, y1) drawn on top.
    fn frame(&self, shift: (f32, f32), occluder: Option<(f32, f32, f32, f32)>) -> Vec<u8> {
        let mut out = Vec::with_capacity(W * H * 3);
        for y in 0..H {
            for x in 0..W {
                let mut v = self.at(x as f32 - shift.0 + 40.0, y as f32 - shift.1 + 40.0);
                if let Some((a, b, c, d)) = occluder {
                    if (x as f32) >= a && (x as f32) < c && (y as f32) >= b && (y as f32) < d {
                        v = 128.0;
                    }
                }
                let g = v.round().clamp(0.0, 255.0) as u8;
                out.extend_from_slice(&[g, g, g]);
            }
        }
        out
    }
}

fn clip<'a>(frames: &'a [&'a [u8]], rows: &'a [usize]) -> Clip<'a> {
    Clip { frames, width: W, height: H, rows, camera: 0 }
}

#[test]
fn klt_tracks_a_known_shift_to_subpixel_accuracy() {
    let tex = Texture::new(1);
    let step = (0.73f32, -0.41f32);
    let n = 20;
    let frames: Vec<Vec<u8>> =
        (0..n).map(|t| tex.frame((step.0 * t as f32, step.1 * t as f32), None)).collect();
    let refs: Vec<&[u8]> = frames.iter().map(Vec::as_slice).collect();
    let rows: Vec<usize> = (0..n).collect();
    let queries: Vec<Query> = grid_queries(W, H, 8)
        .into_iter()
        .filter(|q| q.x > 20.0 && q.x < W as f32 - 20.0 && q.y > 20.0 && q.y < H as f32 - 20.0)
        .collect();
    let tracks = KltTracker::default().track(&clip(&refs, &rows), &queries).unwrap();
    let mut errors = Vec::new();
    for (p, q) in queries.iter().enumerate() {
        for t in 0..n {
            if tracks.vis(t, p) {
                let (x, y) = tracks.pos(t, p);
                let (ex, ey) = (q.x + step.0 * t as f32, q.y + step.1 * t as f32);
                errors.push(((x - ex).powi(2) + (y - ey).powi(2)).sqrt());
            }
        }
    }
    errors.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let median = errors[errors.len() / 2];
    assert!(
        errors.len() as f32 > 0.9 * (queries.len() * n) as f32,
        "most points stay visible: {} of {}",
        errors.len(),
        queries.len() * n
    );
    assert!(median < 0.3, "median error {median} px");
}

#[test]
fn klt_flags_occluded_points() {
    let tex = Texture::new(2);
    let n = 16;
    // A flat occluder slides in from the left over the static texture, 4 px per frame.
    let occ = |t: usize| Some((0.0, 0.0, 4.0 * t as f32, H as f32));
    let frames: Vec<Vec<u8>> = (0..n).map(|t| tex.frame((0.0, 0.0), occ(t))).collect();
    let refs: Vec<&[u8]> = frames.iter().map(Vec::as_slice).collect();
    let rows: Vec<usize> = (0..n).collect();
    let queries = grid_queries(W, H, 10);
    let tracks = KltTracker::default().track(&clip(&refs, &rows), &queries).unwrap();
    let (mut covered, mut flagged, mut open, mut kept) = (0, 0, 0, 0);
    for (p, q) in queries.iter().enumerate() {
        let t = n - 1;
        if q.x < 4.0 * t as f32 - 3.0 {
            covered += 1;
            flagged += usize::from(!tracks.vis(t, p));
        } else if q.x > 4.0 * t as f32 + 10.0 {
            open += 1;
            kept += usize::from(tracks.vis(t, p));
        }
    }
    assert!(covered > 10 && open > 10);
    assert!(flagged == covered, "occluded points must be invisible: {flagged}/{covered}");
    assert!(kept as f32 >= 0.9 * open as f32, "unoccluded points stay visible: {kept}/{open}");
}

#[test]
fn static_clips_are_unusable_and_moving_ones_yield_flows() {
    let tex = Texture::new(3);
    let cfg = FlowConfig { future_offset: 10, ..FlowConfig::default() };
    let n = cfg.future_offset + 1;
    let rows: Vec<usize> = (0..n).collect();
    let sampled = sample_frames(n, cfg.time_samples);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let still: Vec<Vec<u8>> = (0..n).map(|_| tex.frame((0.0, 0.0), None)).collect();
    let refs: Vec<&[u8]> = still.iter().map(Vec::as_slice).collect();
    let f = extract_clip(&mut KltTracker::default(), &clip(&refs, &rows), &sampled, &cfg, &mut rng)
        .unwrap();
    assert!(!f.usable && f.moving == 0 && f.valid.iter().all(|v| !v));
    // A textured square moves right by 1 px per frame over a static background.
    let moving: Vec<Vec<u8>> = (0..n)
        .map(|t| {
            let bg = tex.frame((0.0, 0.0), None);
            let fg = tex.frame((t as f32 + 57.0, 31.0), None);
            let mut out = bg.clone();
            for y in 30..60 {
                for x in (40 + t)..(70 + t) {
                    let o = (y * W + x) * 3;
                    out[o..o + 3].copy_from_slice(&fg[o..o + 3]);
                }
            }
            out
        })
        .collect();
    let refs: Vec<&[u8]> = moving.iter().map(Vec::as_slice).collect();
    let f = extract_clip(&mut KltTracker::default(), &clip(&refs, &rows), &sampled, &cfg, &mut rng)
        .unwrap();
    assert!(f.usable && f.moving >= 3, "moving flows: {}", f.moving);
    let valid = f.valid.iter().filter(|v| **v).count();
    assert!(valid >= 3 && valid <= cfg.budget);
    // Every kept flow starts on the square and ends about 10 px to the right.
    for k in 0..cfg.budget {
        if !f.valid[k] {
            continue;
        }
        let o = k * cfg.time_samples * 3;
        let (x0, y0) = (f.points[o] * W as f32, f.points[o + 1] * H as f32);
        let e = o + (cfg.time_samples - 1) * 3;
        assert!(x0 > 38.0 && x0 < 72.0 && y0 > 28.0 && y0 < 62.0, "start ({x0}, {y0})");
        if f.points[e + 2] > 0.5 {
            let dx = f.points[e] * W as f32 - x0;
            assert!((dx - 10.0).abs() < 1.0, "moved {dx} px");
        }
    }
}

/// Collects `episodes` expert episodes of `task` from `seed` at 64x48 PNG into `root`.
fn collect_small(
    root: &std::path::Path,
    task: TaskKind,
    episodes: usize,
    seed: u64,
    workers: usize,
) -> Arc<LeRobotDataset> {
    let cfg = CollectConfig {
        seed,
        image_size: (64, 48),
        storage: Storage::Image,
        workers,
        ..CollectConfig::new(task, episodes, root)
    };
    collect(&cfg, |_, _| {}).unwrap();
    Arc::new(LeRobotDataset::open(root).unwrap())
}

#[test]
fn sim_flows_sidecar_resume_and_settings() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    let ds = collect_small(&root, TaskKind::MoveBox, 2, 3, 2);
    let cams = vec!["observation.images.front".to_string(), "observation.images.hand".to_string()];
    let frames = Arc::new(FrameStore::build(&ds, &cams, 64, 48, None).unwrap());
    let flow_cfg = FlowConfig { clip_stride: 30, ..FlowConfig::default() };
    let make = || -> vip_flow::Result<Box<dyn Tracker>> {
        Ok(Box::new(SimTracker::new(ds.clone(), &cams, 64, 48)?))
    };
    // One extraction into the sidecar of `ds` with the sim tracker.
    let extract = |config: &FlowConfig, shard, workers| {
        let plan = ExtractPlan { config, tracker: "sim", shard, workers };
        extract_dataset(ds.clone(), frames.clone(), &plan, &make, &|_, _| {})
    };
    // Shard 0 of 2 first: episode 0 only.
    let s = extract(&flow_cfg, (0, 2), 1).unwrap();
    assert_eq!((s.episodes_done, s.episodes_complete, s.episodes_total), (1, 1, 2));
    let s = extract(&flow_cfg, (0, 1), 2).unwrap();
    assert_eq!(
        (s.episodes_done, s.episodes_skipped, s.episodes_complete),
        (1, 1, 2),
        "resumes: only episode 1 is new"
    );
    for sub in ["flows", "flows/parts"] {
        let hidden: Vec<_> = std::fs::read_dir(root.join(sub))
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with('.'))
            .collect();
        assert!(hidden.is_empty(), "temporaries left in {sub}: {hidden:?}");
    }
    let side = FlowSidecar::open(&root).unwrap();
    assert_eq!(side.meta.tracker, "sim");
    let usable = side.usable_rows();
    assert!(!usable.is_empty(), "the arm moves: some clips must be usable");
    // The very first clip of an episode: the arm starts moving at once in the hand camera.
    let first = &side.clips[&(ds.episodes[0].from_index, 1)];
    assert_eq!(first.points.len(), flow_cfg.budget * flow_cfg.time_samples * 3);
    // Other settings for the same sidecar are refused.
    let other = FlowConfig { grid: 5, ..flow_cfg.clone() };
    let e = extract(&other, (0, 1), 1).err().unwrap().to_string();
    assert!(e.contains("other settings"), "{e}");
    assert!(extract(&flow_cfg, (2, 2), 1).is_err(), "bad shard");
}

/// FNV-1a over every stored clip of a sidecar, in (row, camera) order: the bits of each
/// point, the validity mask, `usable` and `moving`.
fn sidecar_digest(root: &std::path::Path) -> (usize, u64) {
    let side = FlowSidecar::open(root).unwrap();
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |bytes: &[u8]| {
        for b in bytes {
            h = (h ^ u64::from(*b)).wrapping_mul(0x0100_0000_01b3);
        }
    };
    for ((row, cam), f) in &side.clips {
        eat(&(*row as u64).to_le_bytes());
        eat(&(*cam as u64).to_le_bytes());
        eat(&[u8::from(f.usable)]);
        eat(&(f.moving as u64).to_le_bytes());
        for p in &f.points {
            eat(&p.to_bits().to_le_bytes());
        }
        eat(&f.valid.iter().map(|v| u8::from(*v)).collect::<Vec<_>>());
    }
    (side.clips.len(), h)
}

#[test]
fn sim_flows_of_evaluation_tasks_stay_bit_identical() {
    // Reference from the tracker before it learnt to replay pretrain_mix scenes (commit
    // 0badf85): the evaluation tasks' exact flows must not change.
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    let ds = collect_small(&root, TaskKind::TransportBox, 1, 5, 1);
    let cams: Vec<String> =
        ["front", "hand"].iter().map(|c| format!("observation.images.{c}")).collect();
    let frames = Arc::new(FrameStore::build(&ds, &cams, 64, 48, None).unwrap());
    let config = FlowConfig { clip_stride: 30, ..FlowConfig::default() };
    let make = || -> vip_flow::Result<Box<dyn Tracker>> {
        Ok(Box::new(SimTracker::new(ds.clone(), &cams, 64, 48)?))
    };
    let plan = ExtractPlan { config: &config, tracker: "sim", shard: (0, 1), workers: 1 };
    extract_dataset(ds.clone(), frames, &plan, &make, &|_, _| {}).unwrap();
    let usable = FlowSidecar::open(&root).unwrap().usable_rows().len();
    assert!(usable > 0, "the arm moves: some clips must be usable");
    let (clips, digest) = sidecar_digest(&root);
    assert_eq!((clips, digest), (14, 16506039345644363738), "sim flows of transport_box changed");
}

/// A `pretrain_mix` expert episode run again live, as `vip collect` ran it.
struct LiveEpisode {
    /// Per frame: one camera's segmentation (body ids).
    segmentation: Vec<Vec<i32>>,
    /// Per frame: the centre of every object in the scene, slot order.
    centres: Vec<Vec<[f64; 3]>>,
    /// Per slot: the object's body id, if the scene has it.
    bodies: Vec<Option<usize>>,
}

/// Runs the expert episode of `seed` for `frames` frames, with camera `camera` at `w` x `h`.
fn live_episode(seed: u64, camera: usize, (w, h): (usize, usize), frames: usize) -> LiveEpisode {
    let mut env = TabletopEnv::with_offscreen(TaskKind::PretrainMix, (640, 480)).unwrap();
    env.reset(seed);
    let mut rig =
        CameraRig::new(&mut env, w, h, RenderOptions { depth: false, segmentation: true }).unwrap();
    let mut expert = Expert::new(&env, seed);
    let bodies: Vec<Option<usize>> = BoxColor::ALL.iter().map(|c| env.cube_body_id(*c)).collect();
    let (mut segs, mut centres) = (Vec::new(), Vec::new());
    for _ in 0..frames {
        segs.push(rig.render_camera(&mut env, camera).unwrap().segmentation.unwrap());
        centres.push(env.cube_colors().iter().map(|c| env.cube_pos(*c)).collect());
        let action = expert.act(&env);
        env.step(&action).unwrap();
    }
    LiveEpisode { segmentation: segs, centres, bodies }
}

#[test]
fn sim_flows_replay_pretrain_mix_scenes() {
    let (w, h) = (128, 96);
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("mix");
    let cfg = CollectConfig {
        seed: 10,
        image_size: (w, h),
        storage: Storage::Image,
        workers: 2,
        ..CollectConfig::new(TaskKind::PretrainMix, 3, &root)
    };
    collect(&cfg, |_, _| {}).unwrap();
    let ds = Arc::new(LeRobotDataset::open(&root).unwrap());
    assert_eq!(ds.episodes.len(), 3, "the expert solved every episode");
    let cams: Vec<String> =
        ["front", "left", "hand"].iter().map(|c| format!("observation.images.{c}")).collect();
    let frames = Arc::new(FrameStore::build(&ds, &cams, w, h, None).unwrap());
    let config = FlowConfig { clip_stride: 30, ..FlowConfig::default() };
    let make = || -> vip_flow::Result<Box<dyn Tracker>> {
        Ok(Box::new(SimTracker::new(ds.clone(), &cams, w, h)?))
    };
    let plan = ExtractPlan { config: &config, tracker: "sim", shard: (0, 1), workers: 2 };
    let s = extract_dataset(ds.clone(), frames.clone(), &plan, &make, &|_, _| {}).unwrap();
    assert_eq!(s.episodes_complete, 3);
    // Every episode has flows, and usable clips: its target is carried across the table.
    let side = FlowSidecar::open(&root).unwrap();
    for ep in &ds.episodes {
        let usable =
            side.usable_rows().iter().filter(|r| (ep.from_index..ep.to_index).contains(*r)).count();
        assert!(usable > 0, "episode {} has no usable clip", ep.episode_index);
    }

    // Strict: points on the target, taken at a frame where it is being carried, land on the
    // target's pixels in the segmentation of a live rerun of the episode, wherever the tracker
    // calls them visible.
    let (poses, pd) = ds.vector("sim.object_poses").unwrap();
    let targets = ds.ints("sim.target_object").unwrap();
    let mut sim = SimTracker::new(ds.clone(), &cams, w, h).unwrap();
    let (mut hits, mut checked, mut moved) = (0usize, 0usize, 0usize);
    for (e, ep) in ds.episodes.iter().enumerate() {
        let LiveEpisode { segmentation: segs, centres, bodies } =
            live_episode(10 + e as u64, 0, (w, h), ep.length);
        let slot = targets[ep.from_index] as usize;
        let body = bodies[slot].expect("the target is in the scene") as i32;
        for (f, c) in centres.iter().enumerate() {
            let recorded = &poses[(ep.from_index + f) * pd..][..pd];
            for (k, p) in c.iter().enumerate() {
                for a in 0..3 {
                    assert!((recorded[k * 7 + a] as f64 - p[a]).abs() < 1e-5, "the rerun differs");
                }
            }
        }
        // The clip over which the target travels farthest.
        let k = config.future_offset;
        let start = (0..ep.length - k)
            .max_by(|&a, &b| {
                let d = |f: usize| {
                    let (p, q) = (centres[f][slot], centres[f + k][slot]);
                    (p[0] - q[0]).hypot(p[1] - q[1])
                };
                d(a).partial_cmp(&d(b)).unwrap()
            })
            .unwrap();
        let rel = sample_frames(k + 1, config.time_samples);
        let rows: Vec<usize> = rel.iter().map(|r| ep.from_index + start + r).collect();
        let queries: Vec<Query> = (0..w * h)
            .filter(|i| segs[start][*i] == body)
            .map(|i| Query { t: 0, x: (i % w) as f32, y: (i / w) as f32 })
            .collect();
        assert!(queries.len() >= 10, "episode {e}: the target covers {} px", queries.len());
        let imgs = clip_images(&frames, 0, &rows);
        let tracks = sim.track(&Clip::of(&frames, &imgs, &rows, 0), &queries).unwrap();
        for (p, q) in queries.iter().enumerate() {
            for (t, r) in rel.iter().enumerate().skip(1) {
                if !tracks.vis(t, p) {
                    continue;
                }
                let (x, y) = tracks.pos(t, p);
                moved += usize::from((x - q.x).hypot(y - q.y) > 2.0);
                checked += 1;
                let seg = &segs[start + r];
                hits += usize::from(seg[y.round() as usize * w + x.round() as usize] == body);
            }
        }
    }
    assert!(checked >= 100 && moved * 2 >= checked, "{checked} visible samples, {moved} moved");
    assert!(hits as f64 >= 0.97 * checked as f64, "on the target: {hits} of {checked}");

    // A dataset whose seeds are not recorded (older `vip collect`) or whose seeds give other
    // scenes is refused with one line, not given wrong flows.
    let info_path = root.join("meta/info.json");
    let info: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&info_path).unwrap()).unwrap();
    let edit = |f: &dyn Fn(&mut serde_json::Value)| {
        let mut v = info.clone();
        f(&mut v);
        std::fs::write(&info_path, serde_json::to_vec(&v).unwrap()).unwrap();
        Arc::new(LeRobotDataset::open(&root).unwrap())
    };
    let old = edit(&|v| {
        v.as_object_mut().unwrap().remove("vip_collect");
    });
    let err = SimTracker::new(old, &cams, w, h).err().expect("refused").to_string();
    assert!(err.contains("seeds") && err.contains("--tracker klt") && !err.contains('\n'), "{err}");
    let shifted = edit(&|v| v["vip_collect"]["settings"]["seed"] = 11.into());
    let mut sim = SimTracker::new(shifted, &cams, w, h).unwrap();
    let rows: Vec<usize> = (0..8).collect();
    let imgs = clip_images(&frames, 0, &rows);
    let err = sim
        .track(&Clip::of(&frames, &imgs, &rows, 0), &[Query { t: 0, x: 5.0, y: 5.0 }])
        .expect_err("refused")
        .to_string();
    assert!(err.contains("does not match") && err.contains("seed 11"), "{err}");
}
