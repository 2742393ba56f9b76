//! Response bodies streamed from the archive: a run's samples as CSV or columnar JSON, over a span,
//! at full resolution or downsampled on the fly. They are written piece by piece into a bounded
//! channel that is the HTTP body, so a run of any length is never held in memory, and the work stops
//! as soon as the client goes away (the channel closes). The MCAP export writes into the same kind of
//! body from its blocking thread ([`BlockingBodyWriter`]).

use std::io::Write;

use axum::body::{Body, Bytes};
use futures_util::StreamExt;
use rt_core::experiment::Sample;
use tokio::sync::mpsc;

use crate::archive::Archive;
use crate::series::{self, SpanDownsampler};

/// Largest `max_points` a request may ask for.
pub const MAX_POINTS: usize = 100_000;
/// Most samples a full-resolution JSON answer may hold (it reads the span once per column; CSV has
/// no limit, it reads it once).
pub const MAX_JSON_SAMPLES: u64 = 2_000_000;
/// Bytes gathered before a piece is sent into the body.
const PIECE_BYTES: usize = 64 * 1024;

type Piece = Result<Bytes, std::io::Error>;

/// A body fed by a channel, and the channel's sending end. The stream is fused: compression layers
/// poll a body once more after it ended, which a bare `unfold` answers with a panic (and a body cut
/// short).
pub fn channel_body() -> (mpsc::Sender<Piece>, Body) {
    let (tx, rx) = mpsc::channel::<Piece>(8);
    let stream = futures_util::stream::unfold(rx, |mut rx| async move { rx.recv().await.map(|piece| (piece, rx)) });
    (tx, Body::from_stream(stream.fuse()))
}

/// The client went away: stop producing.
#[derive(Debug)]
pub struct ClientGone;

/// Buffers text into [`PIECE_BYTES`] pieces and sends them into the body (async side).
pub struct BodyWriter {
    tx: mpsc::Sender<Piece>,
    buffer: Vec<u8>,
}

impl BodyWriter {
    pub fn new(tx: mpsc::Sender<Piece>) -> BodyWriter {
        BodyWriter { tx, buffer: Vec::with_capacity(PIECE_BYTES + 4096) }
    }

    pub fn buffer(&mut self) -> &mut Vec<u8> {
        &mut self.buffer
    }

    /// Sends the buffer once it is a piece's size.
    pub async fn maybe_send(&mut self) -> Result<(), ClientGone> {
        if self.buffer.len() >= PIECE_BYTES { self.send().await } else { Ok(()) }
    }

    /// Sends whatever is buffered.
    pub async fn send(&mut self) -> Result<(), ClientGone> {
        if self.buffer.is_empty() {
            return Ok(());
        }
        let piece = Bytes::from(std::mem::replace(&mut self.buffer, Vec::with_capacity(PIECE_BYTES + 4096)));
        self.tx.send(Ok(piece)).await.map_err(|_| ClientGone)
    }

    /// Ends the body with an error, so the client sees a broken download rather than a short one.
    pub async fn fail(self, message: String) {
        let _ = self.tx.send(Err(std::io::Error::other(message))).await;
    }
}

/// A `Write` into the body for a producer on a blocking thread (the MCAP writer).
pub struct BlockingBodyWriter {
    tx: mpsc::Sender<Piece>,
    buffer: Vec<u8>,
}

impl BlockingBodyWriter {
    pub fn new(tx: mpsc::Sender<Piece>) -> BlockingBodyWriter {
        BlockingBodyWriter { tx, buffer: Vec::with_capacity(2 * PIECE_BYTES) }
    }
}

impl Write for BlockingBodyWriter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.buffer.extend_from_slice(buf);
        if self.buffer.len() >= PIECE_BYTES {
            self.flush()?;
        }
        Ok(buf.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        if !self.buffer.is_empty() {
            let piece = Bytes::from(std::mem::take(&mut self.buffer));
            self.tx.blocking_send(Ok(piece)).map_err(|_| std::io::Error::other("the client went away"))?;
        }
        Ok(())
    }
}

/// A time span of a run, seconds from its start (inclusive at both ends).
#[derive(Debug, Clone, Copy)]
pub struct Span {
    pub from_s: f64,
    pub to_s: f64,
}

impl Span {
    fn contains(&self, t_s: f64) -> bool {
        t_s >= self.from_s && t_s <= self.to_s
    }
}

/// Reads a run's samples within a span, chunk by chunk, starting at the chunk that holds the span's
/// first sample (sample `seq` is at `seq / rate_hz` seconds).
pub struct SpanCursor {
    archive: Archive,
    run_id: i64,
    span: Span,
    after_seq: i64,
    done: bool,
}

impl SpanCursor {
    pub async fn new(archive: &Archive, run_id: i64, rate_hz: f64, span: Span) -> sqlx::Result<SpanCursor> {
        let first_seq = (span.from_s.max(0.0) * rate_hz).floor();
        let first_seq = if first_seq.is_finite() { first_seq.min(u64::MAX as f64) as u64 } else { 0 };
        let start = archive.chunk_start_for(run_id, first_seq).await?;
        Ok(SpanCursor { archive: archive.clone(), run_id, span, after_seq: start as i64 - 1, done: false })
    }

    /// The next chunk's samples inside the span (possibly none), or `None` past its end.
    pub async fn next(&mut self) -> sqlx::Result<Option<Vec<Sample>>> {
        if self.done {
            return Ok(None);
        }
        let Some(mut chunk) = self.archive.sample_chunk_after(self.run_id, self.after_seq).await? else {
            self.done = true;
            return Ok(None);
        };
        self.after_seq = chunk.last().map_or(i64::MAX, |s| s.seq as i64);
        if chunk.last().is_some_and(|s| s.t_s > self.span.to_s) {
            self.done = true;
        }
        chunk.retain(|s| self.span.contains(s.t_s));
        Ok(Some(chunk))
    }
}

/// Refuses a damaged span before the first byte of its download: [`Archive::verify_chunks`] over
/// the chunks the span's stream would read (from the chunk holding its first sample to the last
/// one starting by its end). A run of any length is checked in the memory of one chunk; the price
/// is one more read of the span's pages, which the stream then mostly finds in the page cache.
/// Damage that appears after this check still ends the body with an error ([`end`]).
pub async fn verify(archive: &Archive, request: &SamplesRequest) -> sqlx::Result<()> {
    let seq_at = |t_s: f64, otherwise: i64| {
        let seq = (t_s * request.rate_hz).floor();
        if seq.is_finite() { seq.clamp(0.0, i64::MAX as f64) as i64 } else { otherwise }
    };
    let first = seq_at(request.span.from_s, 0).max(0) as u64;
    let start = archive.chunk_start_for(request.run_id, first).await?;
    let end = seq_at(request.span.to_s, i64::MAX).saturating_add(1);
    let start = i64::try_from(start).unwrap_or(i64::MAX);
    archive.verify_chunks(request.run_id, start, end).await
}

/// What a samples request streams.
pub struct SamplesRequest {
    pub run_id: i64,
    pub rate_hz: f64,
    /// Samples the whole run holds.
    pub run_samples: i64,
    pub span: Span,
}

/// Sends downsampled samples as CSV.
pub async fn csv_of(samples: Vec<Sample>, mut out: BodyWriter) {
    series::csv_header(out.buffer());
    for s in &samples {
        series::csv_row(out.buffer(), s);
        if out.maybe_send().await.is_err() {
            return;
        }
    }
    let _ = out.send().await;
}

/// Why a streamed body stopped early.
enum Stopped {
    /// The client left: nothing more to do.
    Gone,
    /// The archive failed: the body ends with an error, so the client sees a broken download.
    Archive(sqlx::Error),
}

impl From<ClientGone> for Stopped {
    fn from(_: ClientGone) -> Stopped {
        Stopped::Gone
    }
}

impl From<sqlx::Error> for Stopped {
    fn from(e: sqlx::Error) -> Stopped {
        Stopped::Archive(e)
    }
}

/// Ends a body that stopped early the way its cause calls for.
async fn end(result: Result<(), Stopped>, out: BodyWriter) {
    if let Err(Stopped::Archive(e)) = result {
        out.fail(format!("the archive failed mid-download: {e}")).await;
    }
}

/// Streams the span as CSV with a header row, in the report's units (one pass).
pub async fn csv(archive: Archive, request: SamplesRequest, mut out: BodyWriter) {
    let result = async {
        series::csv_header(out.buffer());
        let mut cursor = SpanCursor::new(&archive, request.run_id, request.rate_hz, request.span).await?;
        while let Some(chunk) = cursor.next().await? {
            chunk.iter().for_each(|s| series::csv_row(out.buffer(), s));
            out.maybe_send().await?;
        }
        Ok(out.send().await?)
    }
    .await;
    end(result, out).await;
}

/// Streams the span at full resolution as columnar JSON: one pass over the span per column, so
/// memory stays one chunk whatever the span's length.
pub async fn json_full(archive: Archive, request: SamplesRequest, mut out: BodyWriter) {
    let result = async {
        let mut returned = 0u64;
        out.buffer().push(b'{');
        for (column, (name, value)) in series::SERIES.iter().enumerate() {
            out.buffer().extend_from_slice(format!("\"{name}\":[").as_bytes());
            let mut cursor = SpanCursor::new(&archive, request.run_id, request.rate_hz, request.span).await?;
            let mut count = 0u64;
            while let Some(chunk) = cursor.next().await? {
                for s in &chunk {
                    if count > 0 {
                        out.buffer().push(b',');
                    }
                    // Writing a number into a Vec cannot fail.
                    let _ = serde_json::to_writer(&mut *out.buffer(), &value(s));
                    count += 1;
                }
                out.maybe_send().await?;
            }
            out.buffer().extend_from_slice(b"],");
            if column == 0 {
                returned = count;
            }
        }
        let tail = serde_json::json!({"run_id": request.run_id, "total_samples": returned,
                                      "run_samples": request.run_samples, "returned": returned});
        // The object's remaining members: the tail's text without its opening brace.
        let tail = tail.to_string();
        out.buffer().extend_from_slice(&tail.as_bytes()[1..]);
        Ok(out.send().await?)
    }
    .await;
    end(result, out).await;
}

/// The span downsampled to at most `max_points` samples in one pass, keeping each time bucket's
/// extremes of θ (memory: `max_points` samples).
pub async fn downsampled(
    archive: &Archive,
    request: &SamplesRequest,
    max_points: usize,
) -> sqlx::Result<(Vec<Sample>, usize)> {
    let Some((first_s, last_s)) = archive.time_span(request.run_id).await? else { return Ok((Vec::new(), 0)) };
    let span = Span { from_s: request.span.from_s.max(first_s), to_s: request.span.to_s.min(last_s) };
    let mut sampler = SpanDownsampler::new(span.from_s, span.to_s, max_points);
    let mut cursor = SpanCursor::new(archive, request.run_id, request.rate_hz, span).await?;
    while let Some(chunk) = cursor.next().await? {
        chunk.iter().for_each(|s| sampler.push(*s));
    }
    let seen = sampler.seen();
    Ok((sampler.finish(), seen))
}
