//! The `pretrain_mix` scenario end to end (seeded looks, the expert, rendering across
//! episodes), and the guarantee that adding it left the evaluation tasks as they were.

use std::collections::BTreeSet;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use vip_sim::camera::{body_bbox, CameraRig, RenderOptions};
use vip_sim::env::TabletopEnv;
use vip_sim::expert::run_expert_episode;
use vip_sim::mjcf::{scene_xml, SceneSpec};
use vip_sim::scene::BoxColor;
use vip_sim::task::{sample_layout, EpisodeLayout, TaskKind};

fn layout(seed: u64) -> EpisodeLayout {
    sample_layout(TaskKind::PretrainMix, &mut ChaCha8Rng::seed_from_u64(seed))
}

fn fnv1a(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3))
}

#[test]
fn layout_and_scene_are_a_function_of_the_seed() {
    for seed in [0, 7, 123] {
        let (a, b) = (layout(seed), layout(seed));
        assert_eq!(a, b);
        let xml = |l: &EpisodeLayout| scene_xml(&SceneSpec::for_layout(l, (640, 480)));
        assert_eq!(xml(&a), xml(&b));
        assert_ne!(xml(&a), xml(&layout(seed + 1)), "another seed must give another scene");
    }
    let mut env = TabletopEnv::new(TaskKind::PretrainMix).unwrap();
    let first = env.reset(5);
    env.reset(6);
    assert_eq!(env.reset(5), first, "reset is a function of the seed alone");
}

#[test]
fn scenes_vary_across_seeds() {
    let layouts: Vec<EpisodeLayout> = (0..40).map(layout).collect();
    let mixes: Vec<_> = layouts.iter().map(|l| l.mix.clone().unwrap()).collect();
    let shapes: BTreeSet<_> =
        mixes.iter().flat_map(|m| m.objects.iter().map(|o| o.geometry.shape.name())).collect();
    assert_eq!(shapes.len(), 4, "shapes seen: {shapes:?}");
    let colours: BTreeSet<_> =
        mixes.iter().flat_map(|m| m.objects.iter().map(|o| o.color_name.clone())).collect();
    assert!(colours.len() >= 8, "colour names seen: {colours:?}");
    let counts: BTreeSet<usize> = layouts.iter().map(|l| l.cubes.len()).collect();
    assert_eq!(counts, (2..=5).collect(), "object counts");
    let distinct = |f: &dyn Fn(&vip_sim::mix::MixScene) -> String| {
        mixes.iter().map(f).collect::<BTreeSet<_>>().len()
    };
    assert_eq!(
        distinct(&|m| format!("{:?}", m.lighting)),
        mixes.len(),
        "every episode has its own light"
    );
    assert_eq!(
        distinct(&|m| format!("{:?}", m.cameras)),
        mixes.len(),
        "every episode has its own camera poses"
    );
    assert_eq!(
        distinct(&|m| format!("{:?}", m.table_rgb)),
        mixes.len(),
        "every episode has its own table colour"
    );
    assert!(mixes.iter().any(|m| m.container) && mixes.iter().any(|m| !m.container));
    // Camera jitter stays small: within 3 cm of the evaluation cameras.
    for m in &mixes {
        for (pose, fixed) in m.cameras.iter().zip(vip_sim::scene::PERIPHERAL_CAMERAS) {
            assert!((0..3).all(|i| (pose.pos[i] - fixed.pos[i]).abs() <= 0.03));
        }
    }
    // The instruction names the target by its colour and shape.
    for (l, m) in layouts.iter().zip(&mixes) {
        let t = &m.objects[l.slot(l.instruction.target).unwrap()];
        let text = l.text();
        assert!(text.contains(&format!("{} {}", t.color_name, t.geometry.shape)), "{text}");
    }
}

#[test]
fn objects_spawn_apart_and_at_rest() {
    let mut env = TabletopEnv::new(TaskKind::PretrainMix).unwrap();
    for seed in 0..15 {
        let l = env.reset(seed);
        let start: Vec<[f64; 3]> = env.cube_colors().iter().map(|c| env.cube_pos(*c)).collect();
        assert_eq!(start.len(), l.cubes.len());
        // Nothing interpenetrates: half a second later no object has moved noticeably.
        env.step_physics(300);
        for (c, p0) in env.cube_colors().iter().zip(&start) {
            let p = env.cube_pos(*c);
            let d =
                ((p[0] - p0[0]).powi(2) + (p[1] - p0[1]).powi(2) + (p[2] - p0[2]).powi(2)).sqrt();
            assert!(d < 0.005, "seed {seed}: {c:?} moved {d} m after spawning");
        }
    }
}

#[test]
fn expert_places_the_target_on_the_mark() {
    let mut env = TabletopEnv::new(TaskKind::PretrainMix).unwrap();
    for seed in 200..206 {
        let o = run_expert_episode(&mut env, seed, |_, _, _| Ok(())).unwrap();
        assert!(o.success, "seed {seed}: reward {} after {} steps", o.reward, o.steps);
        let l = env.layout();
        let goal = l.mix.as_ref().unwrap().goal;
        let p = env.cube_pos(l.instruction.target);
        assert!((p[0] - goal[0]).hypot(p[1] - goal[1]) < 0.03);
        assert!(!env.cube_touches_fingers(l.instruction.target));
    }
}

#[test]
fn rig_follows_the_scene_from_episode_to_episode() {
    let mut env = TabletopEnv::new(TaskKind::PretrainMix).unwrap();
    let (w, h) = (96, 72);
    let mut rig =
        CameraRig::new(&mut env, w, h, RenderOptions { depth: false, segmentation: true }).unwrap();
    let mut fronts = Vec::new();
    for seed in [1, 2, 1] {
        let l = env.reset(seed);
        let frames = rig.render(&mut env).unwrap();
        let body = env.cube_body_id(l.instruction.target).unwrap() as i32;
        let seg = frames.cameras[0].segmentation.as_ref().unwrap();
        assert!(
            body_bbox(seg, w, body).is_some(),
            "seed {seed}: target not segmented in the front camera"
        );
        fronts.push(frames.cameras[0].rgb.clone());
    }
    assert_ne!(fronts[0], fronts[1], "a new episode must look different");
    assert_eq!(
        fronts[0], fronts[2],
        "the same seed must render the same image after a scene change"
    );
}

#[test]
fn evaluation_tasks_are_unchanged() {
    // Recorded before pretrain_mix existed: the MJCF hash and the expert's episode lengths.
    let xml_hash = [
        (TaskKind::MoveBox, 0x5b3b_0143_316b_c750u64),
        (TaskKind::TransportBox, 0xa3bd_bbc2_7eb2_276f),
        (TaskKind::StackBoxes, 0xa3bd_bbc2_7eb2_276f),
    ];
    for (task, want) in xml_hash {
        let spec = SceneSpec {
            cubes: BoxColor::ALL[..task.num_cubes()].to_vec(),
            offscreen: (640, 480),
            mix: None,
        };
        assert_eq!(fnv1a(&scene_xml(&spec)), want, "{task}: the scene changed");
        let layout = sample_layout(task, &mut ChaCha8Rng::seed_from_u64(3));
        assert_eq!(SceneSpec::for_layout(&layout, (640, 480)), spec);
    }
    let steps = [
        (TaskKind::MoveBox, [151, 160, 185]),
        (TaskKind::TransportBox, [177, 168, 187]),
        (TaskKind::StackBoxes, [306, 374, 370]),
    ];
    for (task, want) in steps {
        let mut env = TabletopEnv::new(task).unwrap();
        for (seed, n) in want.into_iter().enumerate() {
            let o = run_expert_episode(&mut env, seed as u64, |_, _, _| Ok(())).unwrap();
            assert!(o.success);
            assert_eq!(o.steps, n, "{task} seed {seed}: the expert's episode changed");
        }
    }
}
