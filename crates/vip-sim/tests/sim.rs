//! End-to-end checks of the simulator: determinism, the expert, IK and joint control,
//! cameras (projection agrees with segmentation and depth), and error cases.

use vip_sim::camera::{body_bbox, camera_model, CameraRig, RenderOptions};
use vip_sim::env::{Action, TabletopEnv};
use vip_sim::expert::{down_quat, run_expert_episode, Expert};
use vip_sim::robot::HOME_QPOS;
use vip_sim::scene::CUBE_SIZE;
use vip_sim::task::TaskKind;

/// Runs an expert episode, recording every robot state and the images every 25 steps.
fn record(
    task: TaskKind,
    seed: u64,
    rig_size: (usize, usize),
) -> (Vec<[f64; 10]>, Vec<Vec<u8>>, bool) {
    let mut env = TabletopEnv::new(task).unwrap();
    let mut rig =
        CameraRig::new(&mut env, rig_size.0, rig_size.1, RenderOptions::default()).unwrap();
    let mut states = Vec::new();
    let mut images = Vec::new();
    let outcome = run_expert_episode(&mut env, seed, |env, _, _| {
        let s = env.robot_state();
        let mut row = [0.0; 10];
        row[..7].copy_from_slice(&s.joint_pos);
        row[7..].copy_from_slice(&s.ee_pos);
        states.push(row);
        if states.len() % 25 == 1 {
            let frames = rig.render(env)?;
            images.push(frames.cameras.iter().flat_map(|c| c.rgb.iter().copied()).collect());
        }
        Ok(())
    })
    .unwrap();
    (states, images, outcome.success)
}

#[test]
fn same_seed_gives_identical_trajectory_and_images() {
    let a = record(TaskKind::TransportBox, 11, (64, 48));
    let b = record(TaskKind::TransportBox, 11, (64, 48));
    assert_eq!(a.0.len(), b.0.len());
    assert!(a.0 == b.0, "trajectories differ");
    assert!(a.1 == b.1, "images differ");
    let c = record(TaskKind::TransportBox, 12, (64, 48));
    assert!(a.0 != c.0, "another seed must give another episode");
}

#[test]
fn expert_solves_a_few_episodes_of_every_task() {
    for task in TaskKind::ALL {
        let mut env = TabletopEnv::new(task).unwrap();
        for seed in 100..103 {
            let o = run_expert_episode(&mut env, seed, |_, _, _| Ok(())).unwrap();
            assert!(o.success, "{task} seed {seed}: reward {} after {} steps", o.reward, o.steps);
            assert!(o.steps < task.max_steps());
        }
    }
}

#[test]
fn expert_styles_differ_between_seeds() {
    // Human-like variety: two seeds on the same layout take different paths and durations.
    let mut lengths = Vec::new();
    for style_seed in [1, 2, 3] {
        let mut env = TabletopEnv::new(TaskKind::MoveBox).unwrap();
        env.reset(5);
        let mut expert = Expert::new(&env, style_seed);
        let mut path = Vec::new();
        while !env.done() {
            let a = expert.act(&env);
            env.step(&a).unwrap();
            path.push(env.robot_state().ee_pos);
        }
        assert!(env.success());
        lengths.push(path.len());
    }
    assert!(lengths.windows(2).any(|w| w[0] != w[1]), "all styles took {lengths:?} steps");
}

#[test]
fn end_effector_and_joint_actions_reach_their_targets() {
    let mut env = TabletopEnv::new(TaskKind::MoveBox).unwrap();
    env.reset(0);
    let target = [0.45, 0.12, 0.55];
    for _ in 0..45 {
        env.step(&Action::EndEffector { pos: target, quat: down_quat(0.3), gripper: 0.06 })
            .unwrap();
    }
    let s = env.robot_state();
    let err: f64 = (0..3).map(|i| (s.ee_pos[i] - target[i]).powi(2)).sum::<f64>().sqrt();
    assert!(err < 0.003, "TCP error {err} m");
    assert!((s.gripper - 0.06).abs() < 0.003, "gripper {}", s.gripper);
    let q = s.ee_quat;
    let want = down_quat(0.3);
    let dot: f64 = (0..4).map(|i| q[i] * want[i]).sum::<f64>().abs();
    assert!(dot > 0.999, "orientation off: {q:?} vs {want:?}");

    let mut q_target = HOME_QPOS;
    q_target[0] += 0.3;
    q_target[3] += 0.2;
    for _ in 0..45 {
        env.step(&Action::Joint { q: q_target, gripper: 0.0 }).unwrap();
    }
    let s = env.robot_state();
    for (i, target) in q_target.iter().enumerate() {
        assert!(
            (s.joint_pos[i] - target).abs() < 0.01,
            "joint {i}: {} vs {}",
            s.joint_pos[i],
            q_target[i]
        );
    }
    assert!(env
        .step(&Action::EndEffector {
            pos: [f64::NAN, 0.0, 0.5],
            quat: [1.0, 0.0, 0.0, 0.0],
            gripper: 0.0
        })
        .is_err());
    assert!(Action::from_slice(&[0.0; 5], true).is_err());
}

#[test]
fn projection_agrees_with_segmentation_and_depth() {
    let mut env = TabletopEnv::new(TaskKind::StackBoxes).unwrap();
    env.reset(4);
    let (w, h) = (154, 112);
    let mut rig =
        CameraRig::new(&mut env, w, h, RenderOptions { depth: true, segmentation: true }).unwrap();
    let frames = rig.render(&mut env).unwrap();
    let mut checked = 0;
    for (cam_index, image) in frames.cameras.iter().enumerate().take(3) {
        let model = camera_model(&env, cam_index, w, h);
        let seg = image.segmentation.as_ref().unwrap();
        let depth = image.depth.as_ref().unwrap();
        for color in env.cube_colors() {
            let body = env.cube_body_id(color).unwrap() as i32;
            // The top face centre is visible from every peripheral camera unless occluded.
            let mut top = env.cube_pos(color);
            top[2] += CUBE_SIZE / 2.0;
            let (u, v, d) = model.project(top);
            let (px, py) = (u.floor() as usize, v.floor() as usize);
            assert!(px < w && py < h, "cube {color:?} projects outside camera {cam_index}");
            if seg[py * w + px] != body {
                continue; // occluded by another cube or the arm
            }
            let measured = depth[py * w + px] as f64;
            assert!(
                (measured - d).abs() < 0.02,
                "cam {cam_index} {color:?}: depth {measured} vs projected {d}"
            );
            let bbox = body_bbox(seg, w, body).unwrap();
            assert!(
                bbox[0] as usize <= px
                    && px < bbox[2] as usize
                    && bbox[1] as usize <= py
                    && py < bbox[3] as usize
            );
            checked += 1;
        }
    }
    assert!(checked >= 10, "only {checked} cube views checked");
}

#[test]
fn bad_image_sizes_are_refused() {
    let mut env = TabletopEnv::new(TaskKind::MoveBox).unwrap();
    let e = CameraRig::new(&mut env, 0, 112, RenderOptions::default()).err().unwrap().to_string();
    assert!(e.contains("between 16"), "{e}");
    let e =
        CameraRig::new(&mut env, 5000, 112, RenderOptions::default()).err().unwrap().to_string();
    assert!(e.contains("5000x112"), "{e}");
}
