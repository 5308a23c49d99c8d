//! The job token: a random secret every worker must present to join.
//!
//! 16 bytes from the kernel's CSPRNG (`/dev/urandom`), hex-encoded: 128
//! bits, so guessing is hopeless and it fits an environment variable.

use std::io::Read;

/// Bytes of randomness in a token.
pub const TOKEN_BYTES: usize = 16;

/// A fresh random token (32 hex characters).
pub fn generate() -> std::io::Result<String> {
    let mut bytes = [0u8; TOKEN_BYTES];
    std::fs::File::open("/dev/urandom")?.read_exact(&mut bytes)?;
    Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
}

/// A short id for this job run (log headers, the `Assign` message): the
/// first 8 hex digits of a fresh random value, never the token itself.
pub fn job_id() -> std::io::Result<String> {
    Ok(generate()?[..8].to_string())
}

#[cfg(test)]
mod tests {
    #[test]
    fn tokens_are_hex_and_differ() {
        let (a, b) = (super::generate().unwrap(), super::generate().unwrap());
        assert_eq!(a.len(), 2 * super::TOKEN_BYTES);
        assert!(a.bytes().all(|c| c.is_ascii_hexdigit()));
        assert_ne!(a, b);
    }
}
