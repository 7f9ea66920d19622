//! Streamed bodies: uploads read frame by frame into the coordinator's intake (counted
//! against the limit as they arrive, never gathered whole), and artifact files sent out in
//! chunks as the coordinator reads and verifies them.

use std::pin::Pin;
use std::task::{Context, Poll};

use axum::body::Bytes;
use axum::extract::Request;
use axum::http::header;
use http_body::{Frame, SizeHint};
use http_body_util::BodyExt;

use super::error::ApiError;
use crate::store::blobs::{BlobError, Intake, Received};

/// Reads a request's body into `intake`. A declared `Content-Length` over the limit is
/// refused before anything is read; a body without one is refused as soon as it passes it.
pub(super) async fn receive(req: Request, mut intake: Intake) -> Result<Received, ApiError> {
    let limit = intake.limit();
    let declared = req
        .headers()
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    let mut body = req.into_body();
    if declared.is_some_and(|n| n > limit) {
        drain(&mut body).await;
        return Err(too_large(limit));
    }
    while let Some(frame) = body.frame().await {
        let frame = frame.map_err(|e| ApiError::BadJson {
            message: format!("could not read the request body: {e}"),
            field: None,
        })?;
        if let Ok(data) = frame.into_data() {
            if let Err(e) = intake.push(&data).await {
                // The intake (and its temporary file) goes first.
                drop(intake);
                if matches!(e, BlobError::TooLarge { .. }) {
                    drain(&mut body).await;
                }
                return Err(refused(e));
            }
        }
    }
    intake.finish().await.map_err(refused)
}

/// Most bytes of a refused body read and discarded before the answer.
const DRAIN_BYTES: u64 = 64 << 20;

/// Reads and discards what remains of a refused body (at most [`DRAIN_BYTES`], for at most
/// 5 s), so that a client still sending it reads the 413 rather than a reset connection; a
/// longer body is cut off and its connection closed.
async fn drain(body: &mut axum::body::Body) {
    let discard = async {
        let mut seen = 0u64;
        while let Some(Ok(frame)) = body.frame().await {
            if let Ok(data) = frame.into_data() {
                seen += data.len() as u64;
                if seen > DRAIN_BYTES {
                    break;
                }
            }
        }
    };
    let _ = tokio::time::timeout(std::time::Duration::from_secs(5), discard).await;
}

fn too_large(limit: u64) -> ApiError {
    ApiError::PayloadTooLarge {
        limit: usize::try_from(limit).unwrap_or(usize::MAX),
    }
}

/// What an upload's failure to store answers: 413 over the limit, 503 for a full disk.
fn refused(e: BlobError) -> ApiError {
    match e {
        BlobError::TooLarge { limit } => too_large(limit),
        BlobError::Full(_) => ApiError::StorageFull,
        other => ApiError::Internal(other.to_string()),
    }
}

/// An artifact file's chunks as a response body of known length. A chunk that is an error
/// (the file does not match its hash) ends the body early, so the connection is closed
/// before the declared length: no client takes it for the complete artifact.
pub(super) struct FileBody {
    pub(super) chunks: tokio::sync::mpsc::Receiver<std::io::Result<Vec<u8>>>,
    pub(super) remaining: u64,
}

impl http_body::Body for FileBody {
    type Data = Bytes;
    type Error = std::io::Error;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, std::io::Error>>> {
        match self.chunks.poll_recv(cx) {
            Poll::Ready(Some(Ok(chunk))) => {
                self.remaining = self.remaining.saturating_sub(chunk.len() as u64);
                Poll::Ready(Some(Ok(Frame::data(Bytes::from(chunk)))))
            }
            Poll::Ready(Some(Err(e))) => Poll::Ready(Some(Err(e))),
            Poll::Ready(None) if self.remaining > 0 => Poll::Ready(Some(Err(
                std::io::Error::other("the artifact file ended early"),
            ))),
            Poll::Ready(None) => Poll::Ready(None),
            Poll::Pending => Poll::Pending,
        }
    }

    fn size_hint(&self) -> SizeHint {
        SizeHint::with_exact(self.remaining)
    }
}
