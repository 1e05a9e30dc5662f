//! Draws stored flows over their frames: each valid flow as a polyline from its start
//! (dot) through its samples, one colour per flow; unusable clips get a red frame.

use vip_data::media::RgbImage;

use crate::extract::ClipFlows;

/// A distinct colour for flow `k`.
pub fn flow_color(k: usize) -> [u8; 3] {
    let h = (k as f32 * 0.618_034) % 1.0;
    let (r, g, b) = hsv(h, 0.9, 1.0);
    [(r * 255.0) as u8, (g * 255.0) as u8, (b * 255.0) as u8]
}

fn hsv(h: f32, s: f32, v: f32) -> (f32, f32, f32) {
    let i = (h * 6.0).floor();
    let f = h * 6.0 - i;
    let (p, q, t) = (v * (1.0 - s), v * (1.0 - f * s), v * (1.0 - (1.0 - f) * s));
    match i as i32 % 6 {
        0 => (v, t, p),
        1 => (q, v, p),
        2 => (p, v, t),
        3 => (p, q, v),
        4 => (t, p, v),
        _ => (v, p, q),
    }
}

fn put(img: &mut RgbImage, x: i64, y: i64, c: [u8; 3]) {
    if x >= 0 && y >= 0 && (x as usize) < img.width && (y as usize) < img.height {
        let o = (y as usize * img.width + x as usize) * 3;
        img.data[o..o + 3].copy_from_slice(&c);
    }
}

/// Draws a line (Bresenham).
pub fn line(img: &mut RgbImage, (x0, y0): (f32, f32), (x1, y1): (f32, f32), c: [u8; 3]) {
    let (mut x, mut y) = (x0.round() as i64, y0.round() as i64);
    let (xe, ye) = (x1.round() as i64, y1.round() as i64);
    let (dx, dy) = ((xe - x).abs(), -(ye - y).abs());
    let (sx, sy) = (if x < xe { 1 } else { -1 }, if y < ye { 1 } else { -1 });
    let mut err = dx + dy;
    loop {
        put(img, x, y, c);
        if x == xe && y == ye {
            break;
        }
        let e2 = 2 * err;
        if e2 >= dy {
            err += dy;
            x += sx;
        }
        if e2 <= dx {
            err += dx;
            y += sy;
        }
    }
}

/// Draws the flows of one clip onto `img` (the clip's first frame, upscaled by `scale`).
pub fn draw_flows(img: &mut RgbImage, flows: &ClipFlows, time_samples: usize, scale: f32) {
    let (w, h) = (img.width as f32, img.height as f32);
    if !flows.usable {
        for x in 0..img.width {
            put(img, x as i64, 0, [255, 0, 0]);
            put(img, x as i64, img.height as i64 - 1, [255, 0, 0]);
        }
    }
    for (k, valid) in flows.valid.iter().enumerate() {
        if !valid {
            continue;
        }
        let c = flow_color(k);
        let at = |s: usize| {
            let o = (k * time_samples + s) * 3;
            (
                flows.points[o] * w - 0.5 * scale,
                flows.points[o + 1] * h - 0.5 * scale,
                flows.points[o + 2] > 0.5,
            )
        };
        let (sx, sy, _) = at(0);
        for dy in -1..=1 {
            for dx in -1..=1 {
                put(img, sx.round() as i64 + dx, sy.round() as i64 + dy, c);
            }
        }
        for s in 1..time_samples {
            let (ax, ay, _) = at(s - 1);
            let (bx, by, vis) = at(s);
            if vis {
                line(img, (ax, ay), (bx, by), c);
            }
        }
    }
}
