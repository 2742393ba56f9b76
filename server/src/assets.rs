//! The console's files, embedded in the binary: `web/static` (stylesheet, scripts, icon) and the
//! npm libraries `build.rs` copies from `web/node_modules` (under `vendor/`), so an installed
//! `muscle-lab` serves the whole console from any directory, and nothing on disk changes it.
//!
//! Pages load them from `/assets/{bundle}/…`, where `bundle` is a hash of every file's content:
//! a new build with any changed file has a new prefix, so those URLs are cached for a year
//! (`immutable`), and the scripts' relative imports (`./common.js`) stay inside one bundle. The
//! unhashed `/static/…` and `/vendor/…` of earlier releases still answer, revalidated every time.

use std::sync::LazyLock;

use axum::extract::Path;
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use rust_embed::{EmbeddedFile, RustEmbed};
use sha2::{Digest, Sha256};

#[derive(RustEmbed)]
#[folder = "../web/static"]
struct Static;

#[derive(RustEmbed)]
#[folder = "$OUT_DIR/vendor"]
struct Vendor;

/// Cache lifetime of a file under its bundle's hash: a year, never revalidated.
const IMMUTABLE: &str = "public, max-age=31536000, immutable";
/// Cache rule of a file under a path without the current hash: revalidate every time (ETag).
const REVALIDATE: &str = "no-cache";

/// The bundle's hash: SHA-256 over every file's path and content hash, 16 hex digits.
static BUNDLE: LazyLock<String> = LazyLock::new(|| {
    let mut files: Vec<(String, [u8; 32])> = Static::iter()
        .filter_map(|p| Static::get(&p).map(|f| (p.to_string(), f.metadata.sha256_hash())))
        .chain(
            Vendor::iter().filter_map(|p| Vendor::get(&p).map(|f| (format!("vendor/{p}"), f.metadata.sha256_hash()))),
        )
        .collect();
    files.sort();
    let mut hash = Sha256::new();
    for (path, digest) in &files {
        hash.update(path.as_bytes());
        hash.update([0]);
        hash.update(digest);
    }
    hash.finalize()[..8].iter().map(|b| format!("{b:02x}")).collect()
});

/// Where the pages load the console's files from: `/assets/{bundle}` (no trailing slash).
pub fn base() -> &'static str {
    static BASE: LazyLock<String> = LazyLock::new(|| format!("/assets/{}", *BUNDLE));
    &BASE
}

/// The bundle's hash alone.
pub fn bundle() -> &'static str {
    &BUNDLE
}

/// An embedded file by its path in the bundle (`js/console.js`, `vendor/uplot.min.css`).
fn find(path: &str) -> Option<EmbeddedFile> {
    match path.strip_prefix("vendor/") {
        Some(name) => Vendor::get(name),
        None => Static::get(path),
    }
}

/// Every path in the bundle, for tests and the tidy check.
pub fn paths() -> Vec<String> {
    Static::iter().map(|p| p.to_string()).chain(Vendor::iter().map(|p| format!("vendor/{p}"))).collect()
}

fn serve(path: &str, cache: &'static str, headers: &HeaderMap) -> Response {
    let Some(file) = find(path) else {
        return (StatusCode::NOT_FOUND, [(header::CACHE_CONTROL, REVALIDATE)], "no such file").into_response();
    };
    let digest = file.metadata.sha256_hash();
    let etag = format!("\"{}\"", digest[..16].iter().map(|b| format!("{b:02x}")).collect::<String>());
    let etag = HeaderValue::from_str(&etag).expect("hex is a valid header value");
    let cache = HeaderValue::from_static(cache);
    if headers.get(header::IF_NONE_MATCH).is_some_and(|v| v == etag) {
        return (StatusCode::NOT_MODIFIED, [(header::ETAG, etag), (header::CACHE_CONTROL, cache)]).into_response();
    }
    let mime =
        HeaderValue::from_str(file.metadata.mimetype()).unwrap_or(HeaderValue::from_static("application/octet-stream"));
    ([(header::CONTENT_TYPE, mime), (header::ETAG, etag), (header::CACHE_CONTROL, cache)], file.data).into_response()
}

/// `GET /assets/{bundle}/{*path}`: immutable under the current hash. Under another (a page from
/// before an upgrade) it is today's file, revalidated, so no stale copy is kept for a year.
pub async fn hashed(Path((bundle, path)): Path<(String, String)>, headers: HeaderMap) -> Response {
    let cache = if bundle == *BUNDLE { IMMUTABLE } else { REVALIDATE };
    serve(&path, cache, &headers)
}

/// `GET /static/{*path}`, the unhashed path of earlier releases.
pub async fn unhashed_static(Path(path): Path<String>, headers: HeaderMap) -> Response {
    serve(&path, REVALIDATE, &headers)
}

/// `GET /vendor/{*path}`, the unhashed path of earlier releases.
pub async fn unhashed_vendor(Path(path): Path<String>, headers: HeaderMap) -> Response {
    serve(&format!("vendor/{path}"), REVALIDATE, &headers)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_bundle_holds_the_console_and_the_npm_files_with_their_types() {
        let paths = paths();
        for path in ["js/console.js", "js/common.js", "console.css", "favicon.svg", "vendor/uplot.iife.min.js"] {
            assert!(paths.iter().any(|p| p == path), "{path} is not embedded: {paths:?}");
        }
        assert_eq!(find("js/console.js").unwrap().metadata.mimetype(), "text/javascript");
        assert_eq!(find("console.css").unwrap().metadata.mimetype(), "text/css");
        assert!(find("../Cargo.toml").is_none() && find("vendor/../console.css").is_none());
        assert_eq!(bundle().len(), 16);
        assert!(base().starts_with("/assets/") && !base().ends_with('/'));
    }
}
