//! The one-byte edits of the fuzz tests of text in files (this crate's `tests/fuzz.rs`, and
//! vip-train's `tests/boundary.rs`, which includes this file): what a mutated config or
//! header gets besides its numbers replaced.

/// Overwrite, insert or delete one byte; positions are taken modulo the length.
#[derive(Debug, Clone)]
pub enum ByteEdit {
    Overwrite(usize, u8),
    Insert(usize, u8),
    Delete(usize),
}

impl ByteEdit {
    /// Applies the edit to `bytes` (overwriting or deleting nothing when they are empty).
    pub fn apply(&self, bytes: &mut Vec<u8>) {
        match *self {
            ByteEdit::Overwrite(p, b) if !bytes.is_empty() => {
                let i = p % bytes.len();
                bytes[i] = b;
            }
            ByteEdit::Insert(p, b) => {
                let i = p % (bytes.len() + 1);
                bytes.insert(i, b);
            }
            ByteEdit::Delete(p) if !bytes.is_empty() => {
                let i = p % bytes.len();
                bytes.remove(i);
            }
            _ => {}
        }
    }
}
