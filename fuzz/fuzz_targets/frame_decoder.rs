//! Fuzz target for the wire-protocol frame decoder, `rt_core::protocol::FrameDecoder`, decoding
//! `ClientRequest`s (what `rt-core serve` reads from every connection: a `ClientMessage` and its
//! optional `id`).
//!
//! Input layout: byte 0 is a set of flags, byte 1 seeds the chunk sizes, the rest is the body.
//! - flags bit 0, the mode: 0 = raw, the body is the byte stream as is (length headers, oversized
//!   frames and skipping, truncation); 1 = framed, the body is split at `0x00` bytes and each piece
//!   is sent as one frame behind a valid length header, so most inputs reach the JSON parser and
//!   `ClientRequest`'s deserializer and `ClientMessage`'s serde derive.
//! - flags bits 1–2, the largest chunk: 1, 8 or 64 bytes, or the whole stream in one push.
//! - flags bit 3: call `reset()` after one chunk (chosen by the seed) mid-stream.
//!
//! The stream is pushed chunk by chunk into one decoder, draining `next_message` after each push.
//! Invariants (any violation panics, which libFuzzer reports as a crash):
//! - nothing panics;
//! - every `Ok` message re-encodes with `encode` into a frame within `MAX_FRAME_BYTES` that decodes
//!   back to an equal message;
//! - an `Oversized { len }` error has `len > MAX_FRAME_BYTES`;
//! - `pending()` never exceeds the bytes pushed since the last `reset()` (with the environment
//!   variable `FRAME_DECODER_LAX_PENDING=1`: those bytes plus the lengths of the oversized frames
//!   announced since, i.e. it tolerates `pending()` counting skip bytes not yet received);
//! - after `reset()`, `pending()` is 0 and no frame comes out;
//! - without a mid-stream reset, the results and the final `pending()` do not depend on chunking
//!   (they equal those of pushing the whole stream at once);
//! - framed mode: exactly one result per frame, never `Oversized`, and nothing pending at the end.

#![no_main]

use std::sync::OnceLock;

use libfuzzer_sys::fuzz_target;
use rt_core::protocol::{ClientRequest, FrameDecoder, FrameError, MAX_FRAME_BYTES, encode};

type Item = Result<ClientRequest, FrameError>;

/// Whether `pending()` may count bytes of an oversized frame that have not arrived yet.
fn lax_pending() -> bool {
    static LAX: OnceLock<bool> = OnceLock::new();
    *LAX.get_or_init(|| std::env::var_os("FRAME_DECODER_LAX_PENDING").is_some_and(|v| v == "1"))
}

/// Chunk sizes from a one-byte seed (xorshift32).
struct Chunks {
    state: u32,
    max: usize,
}

impl Chunks {
    fn new(seed: u8, max: usize) -> Chunks {
        Chunks {
            state: (u32::from(seed) + 1).wrapping_mul(0x9E37_79B9),
            max,
        }
    }

    fn next(&mut self) -> usize {
        self.state ^= self.state << 13;
        self.state ^= self.state >> 17;
        self.state ^= self.state << 5;
        if self.max == usize::MAX {
            usize::MAX
        } else {
            1 + self.state as usize % self.max
        }
    }
}

/// What one pass over a stream produced.
struct Outcome {
    items: Vec<Item>,
    /// `pending()` after the last push and drain, before the final reset.
    pending: usize,
}

fn check_pending(decoder: &FrameDecoder, pushed: usize, announced: usize, stream: &[u8]) {
    let pending = decoder.pending();
    let bound = if lax_pending() {
        pushed.saturating_add(announced)
    } else {
        pushed
    };
    assert!(
        pending <= bound,
        "pending() = {pending} exceeds the {pushed} bytes pushed since the last reset \
         (oversized frames announced since: {announced} bytes; stream {} bytes)",
        stream.len()
    );
}

fn check_reset(decoder: &mut FrameDecoder) {
    decoder.reset();
    assert_eq!(decoder.pending(), 0, "pending() after reset()");
    assert!(decoder.next_frame().is_none(), "a frame came out right after reset()");
}

/// Re-encodes a decoded message and decodes it again.
fn round_trip(message: &ClientRequest) {
    let frame = encode(message);
    let len = u32::from_be_bytes([frame[0], frame[1], frame[2], frame[3]]) as usize;
    assert_eq!(len, frame.len() - 4, "encode wrote a wrong length header");
    assert!(
        len <= MAX_FRAME_BYTES,
        "encode made a {len}-byte frame that the decoder refuses"
    );
    let mut decoder = FrameDecoder::new();
    decoder.push(&frame);
    match decoder.next_message::<ClientRequest>() {
        Some(Ok(back)) => assert_eq!(
            &back,
            message,
            "re-encoded message decodes differently; payload {:?}",
            String::from_utf8_lossy(&frame[4..])
        ),
        other => panic!(
            "re-encoded message does not decode: {other:?}; payload {:?}",
            String::from_utf8_lossy(&frame[4..])
        ),
    }
    assert!(decoder.next_frame().is_none());
    assert_eq!(decoder.pending(), 0);
}

/// Pushes `stream` in chunks, draining after every push and checking the invariants as it goes.
fn feed(stream: &[u8], mut chunks: Chunks, reset_after: Option<usize>) -> Outcome {
    let mut decoder = FrameDecoder::new();
    let mut items = Vec::new();
    // Since the last reset: bytes pushed, and lengths announced by oversized frames.
    let mut pushed = 0usize;
    let mut announced = 0usize;
    let mut rest = stream;
    let mut index = 0usize;
    while !rest.is_empty() {
        let n = chunks.next().min(rest.len());
        let (chunk, tail) = rest.split_at(n);
        rest = tail;
        decoder.push(chunk);
        pushed += n;
        check_pending(&decoder, pushed, announced, stream);
        while let Some(item) = decoder.next_message::<ClientRequest>() {
            match &item {
                Ok(message) => round_trip(message),
                Err(FrameError::Oversized { len }) => {
                    assert!(
                        *len > MAX_FRAME_BYTES,
                        "Oversized error for a {len}-byte frame"
                    );
                    announced = announced.saturating_add(*len);
                }
                Err(FrameError::Malformed(_)) => {}
            }
            items.push(item);
            check_pending(&decoder, pushed, announced, stream);
        }
        if reset_after == Some(index) {
            check_reset(&mut decoder);
            pushed = 0;
            announced = 0;
        }
        index += 1;
    }
    let pending = decoder.pending();
    check_reset(&mut decoder);
    Outcome { items, pending }
}

fuzz_target!(|data: &[u8]| {
    let [flags, seed, body @ ..] = data else {
        return;
    };
    let framed = flags & 1 == 1;
    let max_chunk = [1, 8, 64, usize::MAX][usize::from((flags >> 1) & 3)];
    let mid_reset = flags & 8 != 0 && !framed;

    let mut frames = 0usize;
    let stream: Vec<u8> = if framed {
        let mut stream = Vec::with_capacity(body.len() + 4);
        for payload in body.split(|&b| b == 0) {
            stream.extend_from_slice(&(payload.len() as u32).to_be_bytes());
            stream.extend_from_slice(payload);
            frames += 1;
        }
        stream
    } else {
        body.to_vec()
    };

    let reset_after = mid_reset.then(|| usize::from(*seed) % 8);
    let chunked = feed(&stream, Chunks::new(*seed, max_chunk), reset_after);

    if framed {
        assert_eq!(chunked.items.len(), frames, "one result per complete frame");
        assert!(
            !chunked
                .items
                .iter()
                .any(|item| matches!(item, Err(FrameError::Oversized { .. }))),
            "a small frame was refused as oversized"
        );
        assert_eq!(chunked.pending, 0, "bytes left pending after complete frames");
    }

    if reset_after.is_none() && max_chunk != usize::MAX {
        let whole = feed(&stream, Chunks::new(*seed, usize::MAX), None);
        assert_eq!(
            chunked.items, whole.items,
            "results depend on how the stream was chunked"
        );
        assert_eq!(
            chunked.pending, whole.pending,
            "pending() depends on how the stream was chunked"
        );
    }
});
