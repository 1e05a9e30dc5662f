//! Worker threads whose panics become errors: a panicking worker must stop the job with a
//! one-line message, never leave it to finish short (a dataset with an episode missing, an
//! evaluation over fewer episodes than asked).

use std::any::Any;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::thread::JoinHandle;

/// The message of a panic payload (what `panic!` was given), or a placeholder for other payloads.
pub fn panic_message(payload: &(dyn Any + Send)) -> String {
    if let Some(s) = payload.downcast_ref::<&str>() {
        (*s).to_string()
    } else if let Some(s) = payload.downcast_ref::<String>() {
        s.clone()
    } else {
        "a panic without a message".to_string()
    }
}

/// Runs `f`; a panic inside it comes back as `Err(message)`. What `f` touched may be half
/// updated, so the caller must treat the error as the end of that unit of work.
pub fn catch<T>(f: impl FnOnce() -> T) -> Result<T, String> {
    catch_unwind(AssertUnwindSafe(f)).map_err(|p| panic_message(p.as_ref()))
}

/// Joins every handle; the first panic's message, if any thread panicked.
pub fn join_all(handles: Vec<JoinHandle<()>>) -> Result<(), String> {
    let mut first = Ok(());
    for h in handles {
        if let Err(p) = h.join() {
            if first.is_ok() {
                first = Err(panic_message(p.as_ref()));
            }
        }
    }
    first
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn panics_become_their_messages() {
        assert_eq!(catch(|| 3), Ok(3));
        assert_eq!(
            catch(|| -> i32 { panic!("index {} out of range", 7) }),
            Err("index 7 out of range".into())
        );
        assert_eq!(catch(|| -> i32 { panic!("literal") }), Err("literal".into()));
        let handles = vec![
            std::thread::spawn(|| {}),
            std::thread::spawn(|| panic!("worker 1 died")),
            std::thread::spawn(|| panic!("worker 2 died")),
        ];
        assert_eq!(join_all(handles), Err("worker 1 died".into()));
        assert_eq!(join_all(vec![std::thread::spawn(|| {})]), Ok(()));
    }
}
