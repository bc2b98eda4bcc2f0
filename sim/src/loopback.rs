//! Extra addresses on the loopback interface (a simulated GigE camera per address), added for
//! as long as a guard lives and removed when it drops: tests and the rig leave `lo` as they
//! found it, also when a test fails (the guard drops while the panic unwinds).

use std::net::Ipv4Addr;
use std::process::Command;

/// Whether `ip` is on `lo`.
pub fn on_loopback(ip: Ipv4Addr) -> bool {
    Command::new("ip")
        .args(["-4", "addr", "show", "dev", "lo"])
        .output()
        .map(|o| String::from_utf8_lossy(&o.stdout).contains(&format!("inet {ip}/")))
        .unwrap_or(false)
}

/// `ip/32` on `lo` while this lives; removed on drop if this guard added it (an address that
/// was there before, e.g. set up by hand, stays).
#[derive(Debug)]
pub struct LoopbackAddress {
    ip: Ipv4Addr,
    added: bool,
}

impl LoopbackAddress {
    /// Add `ip/32` to `lo` unless it is there; the error says why it cannot be (needs root).
    pub fn acquire(ip: Ipv4Addr) -> Result<Self, String> {
        if on_loopback(ip) {
            return Ok(LoopbackAddress { ip, added: false });
        }
        let out = Command::new("ip")
            .args(["addr", "add", &format!("{ip}/32"), "dev", "lo"])
            .output()
            .map_err(|e| format!("running `ip addr add` (is iproute2 installed?): {e}"))?;
        if out.status.success() {
            return Ok(LoopbackAddress { ip, added: true });
        }
        if on_loopback(ip) {
            // Added meanwhile by someone else: theirs to remove.
            return Ok(LoopbackAddress { ip, added: false });
        }
        Err(format!(
            "`ip addr add {ip}/32 dev lo` failed (needs root): {}",
            String::from_utf8_lossy(&out.stderr).trim()
        ))
    }

    /// For tests: the guard, or None after saying why on stderr (not root: the test skips).
    pub fn acquire_or_skip(ip: Ipv4Addr) -> Option<Self> {
        match Self::acquire(ip) {
            Ok(g) => Some(g),
            Err(e) => {
                eprintln!("skipping: {e}");
                None
            }
        }
    }

    pub fn ip(&self) -> Ipv4Addr {
        self.ip
    }

    /// Whether this guard added the address (and so removes it).
    pub fn added(&self) -> bool {
        self.added
    }
}

impl Drop for LoopbackAddress {
    fn drop(&mut self) {
        if self.added {
            let removed = Command::new("ip")
                .args(["addr", "del", &format!("{}/32", self.ip), "dev", "lo"])
                .output();
            if !removed.is_ok_and(|o| o.status.success()) {
                eprintln!("focusd-sim: could not remove {}/32 from lo", self.ip);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_added_address_is_removed_on_drop_and_a_present_one_stays() {
        let ip = Ipv4Addr::new(127, 0, 0, 97);
        if on_loopback(ip) {
            eprintln!("skipping: {ip} is already on lo");
            return;
        }
        let guard = match LoopbackAddress::acquire(ip) {
            Ok(g) => g,
            Err(e) => {
                eprintln!("skipping: {e}");
                return;
            }
        };
        assert!(guard.added() && on_loopback(ip));
        {
            // A second guard finds it there and leaves it.
            let again = LoopbackAddress::acquire(ip).unwrap();
            assert!(!again.added());
        }
        assert!(on_loopback(ip), "the second guard must not remove it");
        drop(guard);
        assert!(!on_loopback(ip), "the guard that added it removes it");
        // Also when a panic unwinds past the guard.
        let r = std::panic::catch_unwind(|| {
            let _g = LoopbackAddress::acquire(ip).unwrap();
            assert!(on_loopback(ip));
            panic!("a failing test");
        });
        assert!(r.is_err());
        assert!(!on_loopback(ip));
    }
}
