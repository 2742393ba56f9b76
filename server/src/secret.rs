//! Fresh secrets from the OS random source: API tokens, one-time sign-in codes, the core link's
//! `core.token`. A leaf: it depends on nothing of the server's.

/// A fresh 256-bit secret as 64 hex digits.
pub fn secret_hex() -> std::io::Result<String> {
    let mut bytes = [0u8; 32];
    getrandom::fill(&mut bytes).map_err(|e| std::io::Error::other(format!("the OS random source failed: {e}")))?;
    Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
}
