//! A minimal HTTP client for the tests: `GET` of a `/metrics` endpoint or a
//! Prometheus API path, and the samples of an exposition text.

use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::Duration;

/// `GET http://addr/path` as HTTP/1.0 (so the server neither chunks nor
/// keeps the connection): (status, body).
pub fn http_get(addr: &str, path: &str) -> std::io::Result<(u16, String)> {
    let mut s = TcpStream::connect(addr)?;
    s.set_read_timeout(Some(Duration::from_secs(10)))?;
    write!(s, "GET {path} HTTP/1.0\r\nHost: {addr}\r\n\r\n")?;
    let mut resp = Vec::new();
    s.read_to_end(&mut resp)?;
    let resp = String::from_utf8_lossy(&resp).into_owned();
    let status = resp.split_whitespace().nth(1).and_then(|c| c.parse().ok()).unwrap_or(0);
    let body = resp.split_once("\r\n\r\n").map(|(_, b)| b.to_string()).unwrap_or_default();
    Ok((status, body))
}

/// Percent-encodes a query-string value.
pub fn urlencode(s: &str) -> String {
    s.bytes()
        .map(|b| match b {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'-' | b'_' | b'.' | b'~' => (b as char).to_string(),
            _ => format!("%{b:02X}"),
        })
        .collect()
}

/// The exposition text at `addr`'s `/metrics`, or "" while it is not up.
pub fn metrics_text(addr: &str) -> String {
    match http_get(addr, "/metrics") {
        Ok((200, body)) => body,
        _ => String::new(),
    }
}

/// The value of the unlabelled sample `name` in an exposition text.
pub fn sample(text: &str, name: &str) -> Option<f64> {
    text.lines()
        .find_map(|l| l.strip_prefix(name).and_then(|r| r.strip_prefix(' ')).and_then(|v| v.trim().parse().ok()))
}

/// The value of the unlabelled sample `name` at `addr`'s `/metrics`, if it is up.
pub fn scrape(addr: &str, name: &str) -> Option<f64> {
    sample(&metrics_text(addr), name)
}
