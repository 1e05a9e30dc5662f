//! The tracker interface: frames of one camera and query points in, a position and a
//! visibility per frame and point out.
//!
//! Coordinates are pixels with the origin at the centre of the top-left pixel, x right and
//! y down (the convention of `optical-flow-lk` and of bilinear sampling).

/// A point to track: the frame it is given in, and where.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Query {
    /// Frame index within the clip.
    pub t: usize,
    /// x (pixels).
    pub x: f32,
    /// y (pixels).
    pub y: f32,
}

/// Tracks of `points` queries over `frames` frames.
#[derive(Debug, Clone, PartialEq)]
pub struct Tracks {
    /// Frames.
    pub frames: usize,
    /// Points.
    pub points: usize,
    /// `[frames][points]` positions.
    pub positions: Vec<(f32, f32)>,
    /// `[frames][points]` visibility.
    pub visible: Vec<bool>,
}

impl Tracks {
    /// Empty tracks (all invisible at the origin).
    pub fn new(frames: usize, points: usize) -> Self {
        Self {
            frames,
            points,
            positions: vec![(0.0, 0.0); frames * points],
            visible: vec![false; frames * points],
        }
    }

    /// Position of point `p` at frame `t`.
    pub fn pos(&self, t: usize, p: usize) -> (f32, f32) {
        self.positions[t * self.points + p]
    }

    /// Visibility of point `p` at frame `t`.
    pub fn vis(&self, t: usize, p: usize) -> bool {
        self.visible[t * self.points + p]
    }

    /// Sets point `p` at frame `t`.
    pub fn set(&mut self, t: usize, p: usize, pos: (f32, f32), vis: bool) {
        self.positions[t * self.points + p] = pos;
        self.visible[t * self.points + p] = vis;
    }
}

/// RGB frames of one camera, `height * width * 3` bytes each, with where they come from.
#[derive(Debug, Clone, Copy)]
pub struct Clip<'a> {
    /// The frames.
    pub frames: &'a [&'a [u8]],
    /// Width (pixels).
    pub width: usize,
    /// Height (pixels).
    pub height: usize,
    /// Dataset rows of the frames (for trackers that replay recorded state).
    pub rows: &'a [usize],
    /// Camera index within the flow configuration's cameras.
    pub camera: usize,
}

impl<'a> Clip<'a> {
    /// Camera `camera`'s clip over dataset `rows` of `store`, whose images `images` the caller
    /// holds (from [`clip_images`]).
    pub fn of(
        store: &vip_data::frames::FrameStore,
        images: &'a [&'a [u8]],
        rows: &'a [usize],
        camera: usize,
    ) -> Self {
        Self { frames: images, width: store.width, height: store.height, rows, camera }
    }
}

/// The images of camera `camera` at dataset `rows` of `store`, for [`Clip::of`].
pub fn clip_images<'s>(
    store: &'s vip_data::frames::FrameStore,
    camera: usize,
    rows: &[usize],
) -> Vec<&'s [u8]> {
    rows.iter().map(|&r| store.frame(camera, r)).collect()
}

/// Something that tracks points through a clip.
pub trait Tracker {
    /// Short name, recorded in the flows metadata.
    fn name(&self) -> String;
    /// Tracks `queries` through `clip`. Queries all given at frame 0 are the common case.
    fn track(&mut self, clip: &Clip, queries: &[Query]) -> crate::Result<Tracks>;
    /// Does it need every frame between the ends (it chains frame to frame)? Trackers that
    /// don't are given only the frames that are stored.
    fn chains(&self) -> bool {
        true
    }
}
