//! What a message may hold once decoded, checked by scanning its bytes before anything is
//! allocated.

use vip_nn::checkpoint::DataSpec;
use vip_nn::policy::PolicyIo;

use crate::error::{Result, ServeError};

/// Deepest nesting a message may have (an observation is a map of arrays: depth 3).
pub const MAX_DEPTH: usize = 16;

/// Bounds on what one message may hold once decoded, checked by a scan of the bytes before
/// anything is allocated.
///
/// Decoding amplifies: each value, even a one-byte nil, becomes a [`ValueRef`] of tens of
/// bytes, so a 64 MiB array of nil would decode into gigabytes. The byte size of a message
/// says nothing about that; these bounds do ([`DecodeLimits::observation`] derives them from
/// the policy's shapes).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DecodeLimits {
    /// Deepest nesting of arrays and maps.
    pub max_depth: usize,
    /// Most values in the whole message (map keys, array items and nested values all count).
    pub max_values: usize,
    /// Most items of one array, or entries of one map.
    pub max_items: usize,
    /// Longest string, in bytes.
    pub max_str: usize,
    /// Longest bin, in bytes.
    pub max_bin: usize,
    /// Most bytes of str and bin in all.
    pub max_bytes: usize,
    /// Whether extension values are allowed (no message of this protocol has one).
    pub allow_ext: bool,
}

impl DecodeLimits {
    /// For messages of any layout (metadata, replies): about a million values at most, so
    /// that decoding needs at most tens of megabytes beyond the message itself.
    pub const GENERIC: DecodeLimits = DecodeLimits {
        max_depth: MAX_DEPTH,
        max_values: 1 << 20,
        max_items: 1 << 20,
        max_str: usize::MAX,
        max_bin: usize::MAX,
        max_bytes: usize::MAX,
        allow_ext: true,
    };
}

impl DecodeLimits {
    /// What one observation for a policy with `io` and `spec` can hold, with room for near
    /// misses (so that a slightly wrong shape is refused by its key's own check, which names
    /// it, rather than here):
    /// - arrays of at most `history x proprio_dim + 4 x cameras + 16` items (`state` and boxes
    ///   sent as plain lists are the longest), maps of at most twice `cameras + 8` entries;
    /// - in all, about twice the values of the largest valid observation (13 per image array,
    ///   one per number of a list);
    /// - strings at most 64 bytes longer than the longest camera name;
    /// - bins of at most one [`MAX_IMAGE_PIXELS`](crate::protocol::MAX_IMAGE_PIXELS) RGB
    ///   frame, and one frame per camera plus an instruction image in all;
    /// - nesting 4 deep (observation map, array map, shape list: 3), no extension values.
    ///
    /// For virt-tiny (2 cameras, state `[2, 6]`): 364 values, so decoding costs a few
    /// kilobytes beyond the message, whatever the message claims.
    pub fn observation(io: &PolicyIo, spec: &DataSpec) -> DecodeLimits {
        let cameras = spec.cameras.len().max(io.cameras);
        let numbers = io.history * io.proprio_dim + 4 * cameras + 16;
        let keys = cameras + 8;
        let frame = crate::protocol::MAX_IMAGE_PIXELS * 3;
        let longest_name = spec.cameras.iter().map(String::len).max().unwrap_or(0);
        DecodeLimits {
            max_depth: 4,
            max_values: 2 * (numbers + io.history + 24 * (cameras + 4)),
            max_items: numbers.max(2 * keys),
            // A text policy's prompt is the longest string a message may hold.
            max_str: match spec.instruction {
                vip_nn::checkpoint::InstructionMode::Text => {
                    (longest_name + 64).max(crate::protocol::MAX_PROMPT_BYTES)
                }
                _ => longest_name + 64,
            },
            max_bin: frame,
            max_bytes: (cameras + 1).saturating_mul(frame).saturating_add(1 << 20),
            allow_ext: false,
        }
    }
}

/// Why a message was refused by [`scan`].
fn limit_error(what: String) -> ServeError {
    ServeError::Request(format!("{what}, more than any valid message holds"))
}

fn truncated(what: &str) -> ServeError {
    ServeError::Request(format!("not a MessagePack message: {what}"))
}

/// Walks one MessagePack value at the start of `bytes` without building it, checking it
/// against `limits`; returns its length in bytes. Uses a stack of at most `max_depth + 1`
/// counters, and refuses a container whose item count exceeds the bytes left (every item
/// takes at least one byte), so neither time nor memory depends on what the headers claim.
pub fn scan(bytes: &[u8], limits: &DecodeLimits) -> Result<usize> {
    let mut pos = 0usize;
    let (mut values, mut text_bytes) = (0usize, 0usize);
    // Values still to read in each open container; the first entry is the top level.
    let mut open: Vec<usize> = Vec::with_capacity(limits.max_depth.min(MAX_DEPTH) + 1);
    open.push(1);
    // Reads a big-endian length of `n` bytes after the marker.
    let length = |pos: usize, n: usize| -> Result<usize> {
        let field = bytes
            .get(pos + 1..pos + 1 + n)
            .ok_or_else(|| truncated("the message ends inside a length"))?;
        Ok(field.iter().fold(0usize, |acc, &b| (acc << 8) | b as usize))
    };
    while let Some(left) = open.last_mut() {
        if *left == 0 {
            open.pop();
            continue;
        }
        *left -= 1;
        values += 1;
        if values > limits.max_values {
            return Err(limit_error(format!("more than {} values", limits.max_values)));
        }
        let marker = *bytes.get(pos).ok_or_else(|| truncated("the message ends early"))?;
        // (header bytes, payload bytes) of a scalar, str, bin or ext; or the items of a container.
        enum Item {
            Flat(usize, usize),
            Text(usize, usize, bool),
            Ext(usize, usize),
            Container(usize, usize),
        }
        let item = match marker {
            0x00..=0x7f | 0xe0..=0xff | 0xc0 | 0xc2 | 0xc3 => Item::Flat(1, 0),
            0xc1 => return Err(truncated("reserved marker byte 0xc1")),
            0xcc | 0xd0 => Item::Flat(1, 1),
            0xcd | 0xd1 => Item::Flat(1, 2),
            0xca | 0xce | 0xd2 => Item::Flat(1, 4),
            0xcb | 0xcf | 0xd3 => Item::Flat(1, 8),
            0xa0..=0xbf => Item::Text(1, (marker & 0x1f) as usize, true),
            0xd9 => Item::Text(2, length(pos, 1)?, true),
            0xda => Item::Text(3, length(pos, 2)?, true),
            0xdb => Item::Text(5, length(pos, 4)?, true),
            0xc4 => Item::Text(2, length(pos, 1)?, false),
            0xc5 => Item::Text(3, length(pos, 2)?, false),
            0xc6 => Item::Text(5, length(pos, 4)?, false),
            0xd4 => Item::Ext(2, 1),
            0xd5 => Item::Ext(2, 2),
            0xd6 => Item::Ext(2, 4),
            0xd7 => Item::Ext(2, 8),
            0xd8 => Item::Ext(2, 16),
            0xc7 => Item::Ext(3, length(pos, 1)?),
            0xc8 => Item::Ext(4, length(pos, 2)?),
            0xc9 => Item::Ext(6, length(pos, 4)?),
            0x90..=0x9f => Item::Container(1, (marker & 0x0f) as usize),
            0xdc => Item::Container(3, length(pos, 2)?),
            0xdd => Item::Container(5, length(pos, 4)?),
            0x80..=0x8f => Item::Container(1, 2 * (marker & 0x0f) as usize),
            0xde => Item::Container(3, 2 * length(pos, 2)?),
            0xdf => Item::Container(5, 2 * length(pos, 4)?),
        };
        let (header, payload) = match item {
            Item::Flat(h, p) => (h, p),
            Item::Text(h, n, is_str) => {
                let (max, kind) =
                    if is_str { (limits.max_str, "string") } else { (limits.max_bin, "bin") };
                if n > max {
                    return Err(limit_error(format!("a {kind} of {n} bytes (at most {max})")));
                }
                text_bytes = text_bytes.saturating_add(n);
                if text_bytes > limits.max_bytes {
                    return Err(limit_error(format!(
                        "more than {} bytes of strings and bins",
                        limits.max_bytes
                    )));
                }
                (h, n)
            }
            Item::Ext(h, n) => {
                if !limits.allow_ext {
                    return Err(ServeError::Request(
                        "a MessagePack extension value (none belongs in this message)".into(),
                    ));
                }
                (h, n)
            }
            Item::Container(h, n) => {
                let (items, kind) = match marker {
                    0x80..=0x8f | 0xde | 0xdf => (n / 2, "a map"),
                    _ => (n, "an array"),
                };
                let rest = bytes.len().saturating_sub(pos + h);
                if n > rest {
                    return Err(truncated(&format!(
                        "{kind} of {items} items in the {rest} bytes left"
                    )));
                }
                if items > limits.max_items {
                    return Err(limit_error(format!(
                        "{kind} of {items} items (at most {})",
                        limits.max_items
                    )));
                }
                if open.len() > limits.max_depth {
                    return Err(limit_error(format!(
                        "arrays or maps nested deeper than {}",
                        limits.max_depth
                    )));
                }
                open.push(n);
                (h, 0)
            }
        };
        pos = pos
            .checked_add(header)
            .and_then(|p| p.checked_add(payload))
            .filter(|&end| end <= bytes.len())
            .ok_or_else(|| truncated("a value runs past the end of the message"))?;
    }
    Ok(pos)
}
