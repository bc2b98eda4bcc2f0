//! A pseudo-terminal pair standing in for a USB CDC-ACM serial port, with its slave device
//! published under a stable path (a symlink), the way udev publishes /dev/serial/by-id links.

use std::ffi::CStr;
use std::io;
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// Errors of pty creation and I/O.
#[derive(Debug, thiserror::Error)]
pub enum PtyError {
    #[error("openpty failed: {0}")]
    Open(#[source] io::Error),
    #[error("could not configure the pty: {0}")]
    Configure(#[source] io::Error),
    #[error("{path} exists and is not a symlink; refusing to replace it")]
    PathOccupied { path: PathBuf },
    #[error("could not create the symlink {path}: {source}")]
    Link {
        path: PathBuf,
        #[source]
        source: io::Error,
    },
}

/// An open pty: the master end (ours) and the slave end, which we keep open so that the line
/// does not hang up when the host closes and reopens the port.
#[derive(Debug)]
pub struct Pty {
    master: OwnedFd,
    _slave: OwnedFd,
    slave_path: PathBuf,
}

fn last_os_error() -> io::Error {
    io::Error::last_os_error()
}

impl Pty {
    /// Opens a pty pair in raw mode with a non-blocking master.
    pub fn open() -> Result<Self, PtyError> {
        let mut master: libc::c_int = -1;
        let mut slave: libc::c_int = -1;
        // SAFETY: the out-pointers are valid; name, termios and winsize may be null.
        let rc = unsafe {
            libc::openpty(
                &mut master,
                &mut slave,
                std::ptr::null_mut(),
                std::ptr::null(),
                std::ptr::null(),
            )
        };
        if rc != 0 {
            return Err(PtyError::Open(last_os_error()));
        }
        // SAFETY: openpty succeeded, so both are fresh descriptors that we now own.
        let (master, slave) =
            unsafe { (OwnedFd::from_raw_fd(master), OwnedFd::from_raw_fd(slave)) };
        set_cloexec(&master).map_err(PtyError::Configure)?;
        set_cloexec(&slave).map_err(PtyError::Configure)?;
        make_raw(&slave).map_err(PtyError::Configure)?;
        make_raw(&master).map_err(PtyError::Configure)?;
        set_nonblocking(&master).map_err(PtyError::Configure)?;
        let slave_path = tty_name(&slave).map_err(PtyError::Configure)?;
        Ok(Self {
            master,
            _slave: slave,
            slave_path,
        })
    }

    /// The slave device, e.g. `/dev/pts/3`.
    pub fn slave_path(&self) -> &Path {
        &self.slave_path
    }

    /// Waits up to `timeout` for the master to become readable; true if it is.
    pub fn wait_readable(&self, timeout: Duration) -> io::Result<bool> {
        let mut pfd = libc::pollfd {
            fd: self.master.as_raw_fd(),
            events: libc::POLLIN,
            revents: 0,
        };
        let ms = timeout.as_millis().min(i32::MAX as u128) as libc::c_int;
        // SAFETY: one valid pollfd.
        let rc = unsafe { libc::poll(&mut pfd, 1, ms) };
        if rc < 0 {
            let err = last_os_error();
            return if err.kind() == io::ErrorKind::Interrupted {
                Ok(false)
            } else {
                Err(err)
            };
        }
        if rc > 0 && pfd.revents & libc::POLLIN == 0 {
            // Hang-up or error without data (not expected while we hold the slave open): do not
            // spin on it.
            std::thread::sleep(timeout);
            return Ok(false);
        }
        Ok(rc > 0)
    }

    /// Reads what is available (non-blocking); `Ok(0)` when nothing is.
    pub fn read(&self, buf: &mut [u8]) -> io::Result<usize> {
        // SAFETY: buf is valid for buf.len() bytes.
        let n = unsafe { libc::read(self.master.as_raw_fd(), buf.as_mut_ptr().cast(), buf.len()) };
        if n < 0 {
            let err = last_os_error();
            return match err.kind() {
                io::ErrorKind::WouldBlock | io::ErrorKind::Interrupted => Ok(0),
                _ => Err(err),
            };
        }
        Ok(n as usize)
    }

    /// Writes what fits (non-blocking); returns the number of bytes written, 0 when the line's
    /// buffer is full (nobody is reading: the bytes are lost, as on a real UART).
    pub fn write(&self, bytes: &[u8]) -> io::Result<usize> {
        // SAFETY: bytes is valid for bytes.len() bytes.
        let n = unsafe { libc::write(self.master.as_raw_fd(), bytes.as_ptr().cast(), bytes.len()) };
        if n < 0 {
            let err = last_os_error();
            return match err.kind() {
                io::ErrorKind::WouldBlock | io::ErrorKind::Interrupted => Ok(0),
                _ => Err(err),
            };
        }
        Ok(n as usize)
    }
}

fn set_cloexec(fd: &OwnedFd) -> io::Result<()> {
    // SAFETY: fcntl on a valid descriptor.
    let rc = unsafe { libc::fcntl(fd.as_raw_fd(), libc::F_SETFD, libc::FD_CLOEXEC) };
    if rc < 0 {
        return Err(last_os_error());
    }
    Ok(())
}

fn set_nonblocking(fd: &OwnedFd) -> io::Result<()> {
    // SAFETY: fcntl on a valid descriptor.
    let flags = unsafe { libc::fcntl(fd.as_raw_fd(), libc::F_GETFL) };
    if flags < 0 {
        return Err(last_os_error());
    }
    // SAFETY: as above.
    let rc = unsafe { libc::fcntl(fd.as_raw_fd(), libc::F_SETFL, flags | libc::O_NONBLOCK) };
    if rc < 0 {
        return Err(last_os_error());
    }
    Ok(())
}

fn make_raw(fd: &OwnedFd) -> io::Result<()> {
    // SAFETY: termios is plain data, filled by tcgetattr before use.
    let mut t: libc::termios = unsafe { std::mem::zeroed() };
    // SAFETY: valid descriptor and pointer.
    if unsafe { libc::tcgetattr(fd.as_raw_fd(), &mut t) } != 0 {
        return Err(last_os_error());
    }
    // SAFETY: valid pointer.
    unsafe { libc::cfmakeraw(&mut t) };
    // SAFETY: valid descriptor and pointer.
    if unsafe { libc::tcsetattr(fd.as_raw_fd(), libc::TCSANOW, &t) } != 0 {
        return Err(last_os_error());
    }
    Ok(())
}

fn tty_name(fd: &OwnedFd) -> io::Result<PathBuf> {
    let mut buf = [0 as libc::c_char; 256];
    // SAFETY: buf is valid for its length.
    let rc = unsafe { libc::ttyname_r(fd.as_raw_fd(), buf.as_mut_ptr(), buf.len()) };
    if rc != 0 {
        return Err(io::Error::from_raw_os_error(rc));
    }
    // SAFETY: ttyname_r wrote a NUL-terminated string into buf.
    let name = unsafe { CStr::from_ptr(buf.as_ptr()) };
    Ok(PathBuf::from(name.to_string_lossy().into_owned()))
}

/// Points the symlink `link` at `target`, atomically replacing an older symlink there.
/// Refuses to replace anything that is not a symlink.
pub fn publish_link(link: &Path, target: &Path) -> Result<(), PtyError> {
    if let Ok(meta) = std::fs::symlink_metadata(link) {
        if !meta.file_type().is_symlink() {
            return Err(PtyError::PathOccupied {
                path: link.to_path_buf(),
            });
        }
    }
    let mut tmp = link.as_os_str().to_owned();
    tmp.push(format!(".tmp{}", std::process::id()));
    let tmp = PathBuf::from(tmp);
    // A leftover from a run that died between its symlink and its rename, if any.
    std::fs::remove_file(&tmp).ok();
    let link_err = |source| PtyError::Link {
        path: link.to_path_buf(),
        source,
    };
    std::os::unix::fs::symlink(target, &tmp).map_err(link_err)?;
    std::fs::rename(&tmp, link).map_err(|e| {
        // The rename's error is the one to report; the temporary link goes with it if it can.
        std::fs::remove_file(&tmp).ok();
        link_err(e)
    })
}

/// Removes the symlink `link` if it still points at `target` (never anything else).
pub fn unpublish_link(link: &Path, target: &Path) {
    if let Ok(dest) = std::fs::read_link(link) {
        if dest == target {
            if let Err(e) = std::fs::remove_file(link) {
                eprintln!("focusd-sim: {} not removed: {e}", link.display());
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::{Read, Write};

    #[test]
    fn bytes_flow_both_ways_through_the_published_link() {
        let dir = tempfile::tempdir().unwrap();
        let link = dir.path().join("ttyFAKE");
        let pty = Pty::open().unwrap();
        publish_link(&link, pty.slave_path()).unwrap();
        let mut host = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .open(&link)
            .unwrap();
        host.write_all(&[1, 2, 0, 3]).unwrap();
        assert!(pty.wait_readable(Duration::from_secs(2)).unwrap());
        let mut buf = [0u8; 16];
        let mut got = Vec::new();
        while got.len() < 4 && pty.wait_readable(Duration::from_millis(500)).unwrap() {
            let n = pty.read(&mut buf).unwrap();
            got.extend_from_slice(&buf[..n]);
        }
        assert_eq!(got, [1, 2, 0, 3], "raw mode must pass bytes unchanged");
        assert_eq!(pty.write(&[9, 0, 10]).unwrap(), 3);
        let mut back = [0u8; 3];
        host.read_exact(&mut back).unwrap();
        assert_eq!(back, [9, 0, 10]);
        unpublish_link(&link, pty.slave_path());
        assert!(std::fs::symlink_metadata(&link).is_err());
    }

    #[test]
    fn refuses_to_replace_a_regular_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("precious");
        std::fs::write(&path, b"keep me").unwrap();
        let pty = Pty::open().unwrap();
        assert!(matches!(
            publish_link(&path, pty.slave_path()),
            Err(PtyError::PathOccupied { .. })
        ));
        assert_eq!(std::fs::read(&path).unwrap(), b"keep me");
    }
}
