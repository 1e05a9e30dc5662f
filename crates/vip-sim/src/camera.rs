//! The four cameras: offscreen RGB, depth and per-pixel segmentation through MuJoCo's own
//! renderer (EGL; Mesa's software renderer on CPU), and the pinhole camera model
//! (intrinsics and extrinsics) needed to project points and boxes.
//!
//! A [`CameraRig`] owns a GL context, which is bound to the thread that made it: make the
//! rig on the worker thread that uses it.
//!
//! Only one thread at a time does GL work ([`GL_LOCK`]): with two workers collecting
//! `pretrain_mix` (a new rendering context every episode) the process now and then crashed
//! inside Mesa's software renderer (`swrast_dri.so`, always at the same instruction), also
//! when only the making and freeing of contexts was serialised. Physics, the expert and the
//! image post-processing still run in parallel.

use std::mem::ManuallyDrop;
use std::sync::{Arc, Mutex};

use mujoco_rs::prelude::*;
use mujoco_rs::renderer::MjRenderer;
use serde::{Deserialize, Serialize};

use crate::env::TabletopEnv;
use crate::scene::CAMERA_NAMES;
use crate::task::TaskKind;
use crate::SimError;

/// Largest accepted image side (pixels).
pub const MAX_IMAGE_SIDE: usize = 2048;
/// Default policy image size (width, height), as in the reference implementation.
pub const DEFAULT_IMAGE_SIZE: (usize, usize) = (154, 112);

/// Checks a requested image size.
pub fn validate_image_size(width: usize, height: usize) -> Result<(), SimError> {
    if !(16..=MAX_IMAGE_SIDE).contains(&width) || !(16..=MAX_IMAGE_SIDE).contains(&height) {
        return Err(SimError::BadImageSize { width, height, max: MAX_IMAGE_SIDE });
    }
    Ok(())
}

/// Parses `WIDTHxHEIGHT` (e.g. `154x112`) and validates it.
pub fn parse_image_size(s: &str) -> Result<(usize, usize), SimError> {
    let bad = || SimError::BadImageSizeSyntax(s.to_string());
    let (w, h) = s.split_once(['x', 'X']).ok_or_else(bad)?;
    let w: usize = w.trim().parse().map_err(|_| bad())?;
    let h: usize = h.trim().parse().map_err(|_| bad())?;
    validate_image_size(w, h)?;
    Ok((w, h))
}

/// What to render besides RGB.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RenderOptions {
    /// Also render metric depth (m along the optical axis).
    pub depth: bool,
    /// Also render per-pixel body ids.
    pub segmentation: bool,
}

/// One camera's images, row-major, top row first.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraImage {
    /// RGB bytes, `height * width * 3`.
    pub rgb: Vec<u8>,
    /// Depth in metres, `height * width`, when requested.
    pub depth: Option<Vec<f32>>,
    /// MuJoCo body id per pixel (-1: background), `height * width`, when requested.
    pub segmentation: Option<Vec<i32>>,
}

/// One observation's images from all cameras, in [`CAMERA_NAMES`] order.
#[derive(Debug, Clone, PartialEq)]
pub struct Frames {
    /// Image width (pixels).
    pub width: usize,
    /// Image height (pixels).
    pub height: usize,
    /// One entry per camera.
    pub cameras: Vec<CameraImage>,
}

/// Pinhole model of one camera at one instant: `u = cx + fx·x/z`, `v = cy + fy·y/z` with
/// (x right, y down, z forward) camera coordinates; pixel (i, j) covers [i, i+1) x [j, j+1).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CameraModel {
    /// Image width (pixels).
    pub width: usize,
    /// Image height (pixels).
    pub height: usize,
    /// Focal length along u (pixels).
    pub fx: f64,
    /// Focal length along v (pixels).
    pub fy: f64,
    /// Principal point u (pixels).
    pub cx: f64,
    /// Principal point v (pixels).
    pub cy: f64,
    /// Camera centre in world coordinates (m).
    pub position: [f64; 3],
    /// World-from-camera rotation, row-major, MuJoCo convention (columns: camera x right,
    /// y up, z backwards, in world coordinates).
    pub rotation: [f64; 9],
}

impl CameraModel {
    /// Projects a world point: `(u, v, depth)`; depth ≤ 0 means behind the camera.
    pub fn project(&self, p: [f64; 3]) -> (f64, f64, f64) {
        let d = [p[0] - self.position[0], p[1] - self.position[1], p[2] - self.position[2]];
        let r = &self.rotation;
        // camera coordinates (MuJoCo): x right, y up, z backwards = Rᵀ d
        let xc = r[0] * d[0] + r[3] * d[1] + r[6] * d[2];
        let yc = r[1] * d[0] + r[4] * d[1] + r[7] * d[2];
        let zc = r[2] * d[0] + r[5] * d[1] + r[8] * d[2];
        let depth = -zc;
        (self.cx + self.fx * xc / depth, self.cy - self.fy * yc / depth, depth)
    }

    /// 3x3 intrinsic matrix, row-major.
    pub fn intrinsic_matrix(&self) -> [f64; 9] {
        [self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0]
    }
}

/// Camera model of camera `index` (in [`CAMERA_NAMES`] order) for the env's current state.
pub fn camera_model(env: &TabletopEnv, index: usize, width: usize, height: usize) -> CameraModel {
    let cam = camera_ids(env.model())[index];
    let fovy = env.model().cam_fovy()[cam].to_radians();
    let fy = (height as f64 / 2.0) / (fovy / 2.0).tan();
    CameraModel {
        width,
        height,
        fx: fy,
        fy,
        cx: width as f64 / 2.0,
        cy: height as f64 / 2.0,
        position: env.data().cam_xpos()[cam],
        rotation: env.data().cam_xmat()[cam],
    }
}

fn camera_ids(model: &MjModel) -> [usize; 4] {
    CAMERA_NAMES.map(|n| {
        model.name_to_id(MjtObjBase::mjOBJ_CAMERA, n).expect("scene defines the four cameras")
    })
}

/// Renders the four cameras of one environment.
///
/// `MjRenderer` only provides the EGL context here; drawing goes through our own scenes and
/// rendering context so that the segmentation pass (MuJoCo's segment/id-colour flags) can
/// share the context. Every draw selects our offscreen buffer first.
///
/// When the env's model changes (every `pretrain_mix` episode compiles its own scene) the
/// rig re-creates its rendering context and scenes for the new model on the next frame.
pub struct CameraRig {
    // Keeps the GL context alive; current on the thread that built the rig. Dropped after
    // `context`, which must be freed while it is current (see `Drop`).
    gl: ManuallyDrop<MjRenderer>,
    /// The model `gl` was built for: used to make its context current.
    gl_model: Arc<MjModel>,
    /// The model `context` and the scenes were made for.
    model: Arc<MjModel>,
    context: ManuallyDrop<MjrContext>,
    scene: MjvScene,
    segmentation_scene: Option<MjvScene>,
    option: MjvOption,
    width: usize,
    height: usize,
    options: RenderOptions,
    camera_ids: [usize; 4],
    near_far: (f32, f32),
    rgb_buffer: Vec<u8>,
    depth_buffer: Vec<f32>,
}

impl CameraRig {
    /// A scene for `task` ([`TabletopEnv::for_images`]) and a rig rendering its cameras at
    /// `width` x `height`.
    pub fn with_scene(
        task: TaskKind,
        width: usize,
        height: usize,
        options: RenderOptions,
    ) -> Result<(TabletopEnv, Self), SimError> {
        let mut env = TabletopEnv::for_images(task, width, height)?;
        let rig = Self::new(&mut env, width, height, options)?;
        Ok((env, rig))
    }

    /// A rig rendering `width` x `height` images of `env`'s scene on this thread.
    pub fn new(
        env: &mut TabletopEnv,
        width: usize,
        height: usize,
        options: RenderOptions,
    ) -> Result<Self, SimError> {
        validate_image_size(width, height)?;
        let (ow, oh) = {
            let g = &env.model().vis().global;
            (g.offwidth as usize, g.offheight as usize)
        };
        if width > ow || height > oh {
            return Err(SimError::Render(format!(
                "{width}x{height} exceeds the scene's offscreen buffer {ow}x{oh}; build the env with a larger offscreen size"
            )));
        }
        let err = |e: mujoco_rs::renderer::RendererError| SimError::Render(format!("{e:?}"));
        let camera_ids = camera_ids(env.model());
        let _gl = GL_LOCK.lock().unwrap_or_else(|e| e.into_inner());
        let mut gl = MjRenderer::builder()
            .width(width as u32)
            .height(height as u32)
            .num_visual_internal_geom(0)
            .camera(MjvCamera::new_fixed(camera_ids[0]))
            .build(env.model())
            .map_err(err)?;
        // One draw leaves the renderer's GL context current on this thread.
        gl.sync_data(env.data_mut()).map_err(err)?;
        gl.render().map_err(err)?;
        // SAFETY: the GL context was made current on this thread by render() above.
        let parts = unsafe { RenderParts::new(env.model(), options) };
        Ok(Self {
            gl: ManuallyDrop::new(gl),
            gl_model: env.model().clone(),
            model: env.model().clone(),
            context: ManuallyDrop::new(parts.context),
            scene: parts.scene,
            segmentation_scene: parts.segmentation_scene,
            option: MjvOption::default(),
            width,
            height,
            options,
            camera_ids,
            near_far: parts.near_far,
            rgb_buffer: vec![0; width * height * 3],
            depth_buffer: vec![0.0; width * height],
        })
    }

    /// Re-creates the rendering context and scenes when `env` holds another model than the
    /// one they were made for.
    /// Call with [`GL_LOCK`] held.
    fn follow_model_locked(&mut self, env: &TabletopEnv) -> Result<(), SimError> {
        if Arc::ptr_eq(&self.model, env.model()) {
            return Ok(());
        }
        self.gl
            .update_hfields_from(&self.gl_model)
            .map_err(|e| SimError::Render(format!("{e:?}")))?;
        // SAFETY: the line above made this rig's GL context current on this thread; the old
        // context is dropped below while it still is.
        let parts = unsafe { RenderParts::new(env.model(), self.options) };
        *self.context = parts.context;
        self.scene = parts.scene;
        self.segmentation_scene = parts.segmentation_scene;
        self.near_far = parts.near_far;
        self.camera_ids = camera_ids(env.model());
        self.model = env.model().clone();
        Ok(())
    }

    /// Image width (pixels).
    pub fn width(&self) -> usize {
        self.width
    }

    /// Image height (pixels).
    pub fn height(&self) -> usize {
        self.height
    }

    /// Renders all four cameras for the env's current state.
    pub fn render(&mut self, env: &mut TabletopEnv) -> Result<Frames, SimError> {
        let mut cameras = Vec::with_capacity(4);
        for i in 0..4 {
            cameras.push(self.render_camera(env, i)?);
        }
        Ok(Frames { width: self.width, height: self.height, cameras })
    }

    /// Renders camera `index` (in [`CAMERA_NAMES`] order).
    pub fn render_camera(
        &mut self,
        env: &mut TabletopEnv,
        index: usize,
    ) -> Result<CameraImage, SimError> {
        let _gl = GL_LOCK.lock().unwrap_or_else(|e| e.into_inner());
        self.follow_model_locked(env)?;
        // Make this rig's GL context current: the scene has no height fields, so this
        // "upload" does nothing else. Several rigs may then share one thread.
        self.gl
            .update_hfields_from(&self.gl_model)
            .map_err(|e| SimError::Render(format!("{e:?}")))?;
        let (w, h) = (self.width, self.height);
        let vp = MjrRectangle::new(0, 0, w as i32, h as i32);
        let mut cam = MjvCamera::new_fixed(self.camera_ids[index]);
        self.scene.update(env.data_mut(), &self.option, &MjvPerturb::default(), &mut cam);
        self.context.offscreen();
        self.scene.render(&vp, &self.context);
        let depth_buf = if self.options.depth { Some(&mut self.depth_buffer[..]) } else { None };
        self.context
            .read_pixels(Some(&mut self.rgb_buffer), depth_buf, &vp)
            .map_err(|e| SimError::Render(format!("reading pixels: {e:?}")))?;
        let rgb = flip_rows(&self.rgb_buffer, h, w * 3);
        let depth = self.options.depth.then(|| {
            let (near, far) = self.near_far;
            let mut d = flip_rows(&self.depth_buffer, h, w);
            for v in &mut d {
                *v = near / (1.0 - *v * (1.0 - near / far));
            }
            d
        });
        let segmentation = match self.segmentation_scene.as_mut() {
            Some(scene) => {
                scene.update(env.data_mut(), &self.option, &MjvPerturb::default(), &mut cam);
                self.context.offscreen();
                scene.render(&vp, &self.context);
                self.context
                    .read_pixels(Some(&mut self.rgb_buffer), None, &vp)
                    .map_err(|e| SimError::Render(format!("reading segmentation: {e:?}")))?;
                Some(decode_segmentation(&self.rgb_buffer, scene, env.model(), w, h))
            }
            None => None,
        };
        Ok(CameraImage { rgb, depth, segmentation })
    }
}

/// Held by the one thread doing GL work (rendering, making or freeing a context).
static GL_LOCK: Mutex<()> = Mutex::new(());

impl Drop for CameraRig {
    fn drop(&mut self) {
        let _gl = GL_LOCK.lock().unwrap_or_else(|e| e.into_inner());
        // Make this rig's context current so MuJoCo frees its GL objects there, then end it.
        let _ = self.gl.update_hfields_from(&self.gl_model);
        // SAFETY: each field is dropped exactly once, here, and never used afterwards.
        unsafe {
            ManuallyDrop::drop(&mut self.context);
            ManuallyDrop::drop(&mut self.gl);
        }
    }
}

/// What a rig renders one model with: MuJoCo's rendering context, the scenes and the depth
/// range.
struct RenderParts {
    context: MjrContext,
    scene: MjvScene,
    segmentation_scene: Option<MjvScene>,
    near_far: (f32, f32),
}

impl RenderParts {
    /// # Safety
    /// A GL context must be current on this thread, and stay current while the returned
    /// context lives and is dropped (see [`MjrContext::new`]).
    unsafe fn new(model: &MjModel, options: RenderOptions) -> Self {
        // SAFETY: forwarded to the caller.
        let mut context = unsafe { MjrContext::new(model) };
        context.offscreen();
        let ngeom = model.ffi().ngeom as usize + 10;
        let scene = MjvScene::new(model, ngeom);
        let segmentation_scene = options.segmentation.then(|| {
            let mut s = MjvScene::new(model, ngeom);
            // SAFETY: only render flags change; all are valid indices of mjvScene.flags.
            unsafe {
                let ffi = s.ffi_mut();
                ffi.flags[MjtRndFlag::mjRND_SEGMENT as usize] = 1;
                ffi.flags[MjtRndFlag::mjRND_IDCOLOR as usize] = 1;
                ffi.flags[MjtRndFlag::mjRND_SHADOW as usize] = 0;
            }
            s
        });
        let (vis, stat) = (model.vis(), model.stat());
        let extent = stat.extent as f32;
        Self {
            context,
            scene,
            segmentation_scene,
            near_far: (vis.map.znear * extent, vis.map.zfar * extent),
        }
    }
}

/// Copies an image stored bottom row first (OpenGL) into top-row-first order.
fn flip_rows<T: Copy>(src: &[T], rows: usize, row_len: usize) -> Vec<T> {
    let mut out = Vec::with_capacity(src.len());
    for r in (0..rows).rev() {
        out.extend_from_slice(&src[r * row_len..(r + 1) * row_len]);
    }
    out
}

/// Decodes MuJoCo's id colours (segid + 1 in 24 bits, bottom row first) to body ids.
fn decode_segmentation(
    buffer: &[u8],
    scene: &MjvScene,
    model: &MjModel,
    width: usize,
    height: usize,
) -> Vec<i32> {
    let geoms = scene.geoms();
    let geom_body = model.geom_bodyid();
    let mut out = vec![-1i32; width * height];
    for row in 0..height {
        let src_row = height - 1 - row;
        for col in 0..width {
            let k = (src_row * width + col) * 3;
            let seg =
                (buffer[k] as i32) | ((buffer[k + 1] as i32) << 8) | ((buffer[k + 2] as i32) << 16);
            if seg == 0 {
                continue;
            }
            let Some(g) = geoms.get((seg - 1) as usize) else { continue };
            if g.objtype == MjtObj::mjOBJ_GEOM as i32 && g.objid >= 0 {
                out[row * width + col] = geom_body[g.objid as usize];
            }
        }
    }
    out
}

/// Tight pixel box (x1, y1, x2, y2; exclusive max) of the pixels whose segmentation is
/// `body`, or `None` when it is not visible.
pub fn body_bbox(segmentation: &[i32], width: usize, body: i32) -> Option<[u32; 4]> {
    let mut b: Option<[u32; 4]> = None;
    for (i, &s) in segmentation.iter().enumerate() {
        if s != body {
            continue;
        }
        let (x, y) = ((i % width) as u32, (i / width) as u32);
        b = Some(match b {
            None => [x, y, x + 1, y + 1],
            Some([x1, y1, x2, y2]) => [x1.min(x), y1.min(y), x2.max(x + 1), y2.max(y + 1)],
        });
    }
    b
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn image_size_parsing() {
        assert_eq!(parse_image_size("154x112").unwrap(), (154, 112));
        assert!(parse_image_size("0x112").unwrap_err().to_string().contains("between 16"));
        assert!(parse_image_size("100000x100").is_err());
        assert!(parse_image_size("abc").unwrap_err().to_string().contains("WIDTHxHEIGHT"));
    }

    #[test]
    fn bbox_of_segmentation() {
        let w = 4;
        let seg = vec![-1, -1, -1, -1, -1, 3, 3, -1, -1, 3, -1, -1];
        assert_eq!(body_bbox(&seg, w, 3), Some([1, 1, 3, 3]));
        assert_eq!(body_bbox(&seg, w, 5), None);
    }
}
