//! Stopping a long command cleanly on SIGINT (Ctrl-C) or SIGTERM (what Slurm and process
//! supervisors send first): the first signal is recorded, with a line on stderr saying what
//! happens next, and the command stops at its next step and writes what it must (a training
//! run, its checkpoint); a second signal ends the process at once, leaving whatever was last
//! written whole (checkpoints are renamed into place, never written where they are read).
//!
//! Only the commands that check [`received`] install the handlers ([`install`]); the others
//! keep the default action, so a Ctrl-C still ends them immediately.

use std::sync::atomic::{AtomicI32, Ordering};

/// The first signal received, or 0.
static RECEIVED: AtomicI32 = AtomicI32::new(0);

/// SIGINT's number, the one Ctrl-C sends (2 on every Unix and in the Windows CRT).
pub const SIGINT: i32 = 2;
/// SIGTERM's number (15 on every Unix).
pub const SIGTERM: i32 = 15;

/// The signal that asked the command to stop, if one has.
pub fn received() -> Option<i32> {
    match RECEIVED.load(Ordering::SeqCst) {
        0 => None,
        s => Some(s),
    }
}

/// The exit code of a command stopped by `signal`: 128 + its number, as a shell reports a
/// process the signal killed (130 for SIGINT, 143 for SIGTERM).
pub fn exit_code(signal: i32) -> u8 {
    (128 + signal).clamp(0, 255) as u8
}

/// Installs the handlers; `what_next` is the line the first signal prints (what the command
/// does before it exits).
pub fn install(what_next: &'static str) -> std::io::Result<()> {
    imp::install(what_next)
}

#[cfg(unix)]
mod imp {
    use super::{RECEIVED, SIGINT, SIGTERM};
    use std::sync::atomic::{AtomicPtr, AtomicUsize, Ordering};

    static MESSAGE: AtomicPtr<u8> = AtomicPtr::new(std::ptr::null_mut());
    static MESSAGE_LEN: AtomicUsize = AtomicUsize::new(0);

    /// Only async-signal-safe calls here: atomics, write(2) and _exit(2).
    extern "C" fn handle(signal: libc::c_int) {
        if RECEIVED
            .compare_exchange(0, signal, Ordering::SeqCst, Ordering::SeqCst)
            .is_err()
        {
            const AGAIN: &[u8] = b"\noctorm: second signal, stopping now\n";
            // SAFETY: write(2) and _exit(2) are async-signal-safe; the buffer is static.
            unsafe {
                libc::write(2, AGAIN.as_ptr().cast(), AGAIN.len());
                libc::_exit(128 + signal);
            }
        }
        let (ptr, len) = (
            MESSAGE.load(Ordering::SeqCst),
            MESSAGE_LEN.load(Ordering::SeqCst),
        );
        if !ptr.is_null() {
            // SAFETY: `ptr` and `len` come from a `&'static str` set before the handler was
            // installed.
            unsafe {
                libc::write(2, ptr.cast(), len);
            }
        }
    }

    pub(super) fn install(what_next: &'static str) -> std::io::Result<()> {
        MESSAGE.store(what_next.as_ptr().cast_mut(), Ordering::SeqCst);
        MESSAGE_LEN.store(what_next.len(), Ordering::SeqCst);
        for signal in [SIGINT, SIGTERM] {
            // SAFETY: a zeroed sigaction with a handler and an empty mask is valid; `handle`
            // only makes async-signal-safe calls. SA_RESTART keeps blocking reads going.
            let ok = unsafe {
                let mut action: libc::sigaction = std::mem::zeroed();
                action.sa_sigaction = handle as extern "C" fn(libc::c_int) as usize;
                action.sa_flags = libc::SA_RESTART;
                libc::sigemptyset(&mut action.sa_mask);
                libc::sigaction(signal, &action, std::ptr::null_mut()) == 0
            };
            if !ok {
                return Err(std::io::Error::last_os_error());
            }
        }
        Ok(())
    }
}

#[cfg(not(unix))]
mod imp {
    use super::{RECEIVED, SIGINT};
    use std::sync::atomic::Ordering;

    /// Ctrl-C through the ctrlc crate (there is no SIGTERM to catch).
    pub(super) fn install(what_next: &'static str) -> std::io::Result<()> {
        ctrlc::set_handler(move || {
            if RECEIVED
                .compare_exchange(0, SIGINT, Ordering::SeqCst, Ordering::SeqCst)
                .is_err()
            {
                eprintln!("\noctorm: second signal, stopping now");
                std::process::exit(128 + SIGINT);
            }
            eprint!("{what_next}");
        })
        .map_err(std::io::Error::other)
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn stopped_commands_exit_as_a_shell_reports_the_signal() {
        assert_eq!(super::exit_code(super::SIGINT), 130);
        assert_eq!(super::exit_code(super::SIGTERM), 143);
    }
}
