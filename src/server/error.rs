//! The one error type of the HTTP layer, its one exhaustive status mapping and the one envelope:
//! `{"error": {"code", "message"}}`. Module errors convert into it here and nowhere else.

use crate::localize::LocalizeError;
use crate::map::MapError;
use crate::plan::PlanError;
use crate::util::ImageDecodeError;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde::Serialize;

#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    /// Malformed request: bad JSON, missing field, bad parameter, non-finite number.
    #[error("{0}")]
    BadRequest(String),
    /// Unknown route, episode or state.
    #[error("{0}")]
    NotFound(String),
    #[error("{0}")]
    MethodNotAllowed(String),
    /// The request body did not arrive within the read timeout.
    #[error("{0}")]
    RequestTimeout(String),
    /// Body over the byte limit or image over the pixel limit.
    #[error("{0}")]
    PayloadTooLarge(String),
    /// Wrong content type, or an image that is not a decodable PNG/JPEG.
    #[error("{0}")]
    UnsupportedMedia(String),
    /// Well-formed but impossible: off the map, in an occupied cell, unreachable.
    #[error("{0}")]
    Unprocessable(String),
    /// A step numbered ahead of its episode, or one that kept losing the race against
    /// concurrent steps of the same episode.
    #[error("{0}")]
    Conflict(String),
    /// Too many open episodes.
    #[error("{0}")]
    TooManyRequests(String),
    /// The extraction queue is full, or the service is not ready.
    #[error("{0}")]
    Unavailable(String),
    /// A failure of the server itself (never a client mistake).
    #[error("{0}")]
    Internal(String),
}

#[derive(Serialize, utoipa::ToSchema)]
pub struct ErrorBody {
    /// Stable machine-readable code, e.g. `bad_request`, `unprocessable`.
    pub code: &'static str,
    pub message: String,
}

#[derive(Serialize, utoipa::ToSchema)]
pub struct ErrorEnvelope {
    pub error: ErrorBody,
}

impl ApiError {
    /// The one status mapping.
    pub fn status_and_code(&self) -> (StatusCode, &'static str) {
        match self {
            ApiError::BadRequest(_) => (StatusCode::BAD_REQUEST, "bad_request"),
            ApiError::NotFound(_) => (StatusCode::NOT_FOUND, "not_found"),
            ApiError::MethodNotAllowed(_) => (StatusCode::METHOD_NOT_ALLOWED, "method_not_allowed"),
            ApiError::RequestTimeout(_) => (StatusCode::REQUEST_TIMEOUT, "request_timeout"),
            ApiError::PayloadTooLarge(_) => (StatusCode::PAYLOAD_TOO_LARGE, "payload_too_large"),
            ApiError::UnsupportedMedia(_) => (StatusCode::UNSUPPORTED_MEDIA_TYPE, "unsupported_media_type"),
            ApiError::Unprocessable(_) => (StatusCode::UNPROCESSABLE_ENTITY, "unprocessable"),
            ApiError::Conflict(_) => (StatusCode::CONFLICT, "conflict"),
            ApiError::TooManyRequests(_) => (StatusCode::TOO_MANY_REQUESTS, "too_many_requests"),
            ApiError::Unavailable(_) => (StatusCode::SERVICE_UNAVAILABLE, "unavailable"),
            ApiError::Internal(_) => (StatusCode::INTERNAL_SERVER_ERROR, "internal"),
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let (status, code) = self.status_and_code();
        if status.is_server_error() {
            tracing::error!(%status, error = %self, "request failed");
        }
        let body = ErrorEnvelope { error: ErrorBody { code, message: self.to_string() } };
        (status, axum::Json(body)).into_response()
    }
}

impl From<ImageDecodeError> for ApiError {
    fn from(e: ImageDecodeError) -> Self {
        match e {
            ImageDecodeError::TooLarge { .. } => ApiError::PayloadTooLarge(e.to_string()),
            ImageDecodeError::Empty
            | ImageDecodeError::UnsupportedFormat(_)
            | ImageDecodeError::Corrupt { .. }
            | ImageDecodeError::Undecodable(_) => ApiError::UnsupportedMedia(e.to_string()),
            // Only files are read (the server's own database images): not the client's doing.
            ImageDecodeError::Io(_) => ApiError::Internal(e.to_string()),
        }
    }
}

impl From<MapError> for ApiError {
    fn from(e: MapError) -> Self {
        match e {
            MapError::OffMap { .. } | MapError::Occupied { .. } | MapError::NotNearGraph { .. } => {
                ApiError::Unprocessable(e.to_string())
            }
            MapError::NonFinite { .. } => ApiError::BadRequest(e.to_string()),
            // The map and graph are the server's own configuration.
            MapError::Io { .. }
            | MapError::Yaml { .. }
            | MapError::Image { .. }
            | MapError::Mrpt { .. }
            | MapError::EmptyGraph
            | MapError::BadTable { .. }
            | MapError::BadOptions(_) => ApiError::Internal(e.to_string()),
        }
    }
}

impl From<super::batcher::BatchError> for ApiError {
    fn from(e: super::batcher::BatchError) -> Self {
        use super::batcher::BatchError as B;
        match e {
            // The client may retry: the queue drains, a stopped worker means the server is going down.
            B::Full(_) | B::Stopped => ApiError::Unavailable(e.to_string()),
            B::Failed(_) => ApiError::Internal(e.to_string()),
        }
    }
}

impl From<PlanError> for ApiError {
    fn from(e: PlanError) -> Self {
        match e {
            PlanError::NoPath { .. } => ApiError::Unprocessable(e.to_string()),
            PlanError::UnknownState { .. } => ApiError::NotFound(e.to_string()),
            PlanError::Map(m) => m.into(),
        }
    }
}

impl From<LocalizeError> for ApiError {
    fn from(e: LocalizeError) -> Self {
        use crate::features::FeatureError as F;
        match e {
            LocalizeError::Param { .. } => ApiError::BadRequest(e.to_string()),
            // estimator=refine on a server without a depth database, or a query of another size.
            LocalizeError::NeedsImage { .. } | LocalizeError::Refine(crate::localize::refine::RefineError::QuerySize { .. }) => {
                ApiError::BadRequest(e.to_string())
            }
            // The database files are the server's own.
            LocalizeError::Refine(_) => ApiError::Internal(e.to_string()),
            LocalizeError::Feature(F::BadImage { .. }) => ApiError::UnsupportedMedia(e.to_string()),
            // The index, the extractor and its weights are the server's own.
            LocalizeError::Feature(_) | LocalizeError::Index(_) | LocalizeError::BatchSize { .. } => {
                ApiError::Internal(e.to_string())
            }
        }
    }
}

impl From<super::viewer::ViewerError> for ApiError {
    fn from(e: super::viewer::ViewerError) -> Self {
        use super::viewer::ViewerError as V;
        match e {
            V::NoMap => ApiError::Unavailable(e.to_string()),
            V::NoReport | V::NotAReportFile { .. } | V::MissingReportFile { .. } | V::UnknownPlace { .. } => ApiError::NotFound(e.to_string()),
            // An index without its database images: nothing to show, not a client mistake.
            V::NoDatabase | V::DatabaseImage { .. } => ApiError::NotFound(e.to_string()),
            V::Io { .. } => ApiError::Internal(e.to_string()),
            V::Map(m) => m.into(),
        }
    }
}

impl From<super::store::StoreError> for ApiError {
    fn from(e: super::store::StoreError) -> Self {
        use super::store::StoreError as S;
        match e {
            S::NotFound { .. } => ApiError::NotFound(e.to_string()),
            S::Full { .. } => ApiError::TooManyRequests(e.to_string()),
            S::Conflict { .. } => ApiError::Conflict(e.to_string()),
            // The client may retry: another replica, or this one once the store is back.
            S::Unreachable { .. } => ApiError::Unavailable(e.to_string()),
            // The store and its URL are the server's own.
            S::Corrupt { .. } | S::BadUrl { .. } => ApiError::Internal(e.to_string()),
        }
    }
}
