//! Connections: the accept loop, with what `axum::serve` leaves out for a service on an open
//! port. A client that sends its request head too slowly (or keeps an idle connection open) is
//! disconnected after `read_timeout`; one that dribbles its body gets 408 at the same deadline
//! (`routes::read_deadline`); beyond `max_connections` open connections a new one is answered
//! 503 with the error envelope and closed, so slow or idle clients cannot take every socket
//! and task from the others.

use super::error::{ErrorBody, ErrorEnvelope};
use axum::Router;
use hyper_util::rt::{TokioIo, TokioTimer};
use std::sync::Arc;
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};

/// What the accept loop enforces.
#[derive(Debug, Clone, Copy)]
pub struct ConnLimits {
    pub max_connections: usize,
    pub read_timeout: Duration,
}

/// Serve `app` on `listener` until `shutdown` resolves, then let open requests finish.
pub async fn serve_connections(
    listener: tokio::net::TcpListener,
    app: Router,
    limits: ConnLimits,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let slots = Arc::new(tokio::sync::Semaphore::new(limits.max_connections));
    let graceful = hyper_util::server::graceful::GracefulShutdown::new();
    let mut shutdown = std::pin::pin!(shutdown);
    loop {
        let tcp = tokio::select! {
            r = listener.accept() => match r {
                Ok((tcp, _)) => tcp,
                // Out of file descriptors (or a connection reset before accept): not fatal;
                // back off briefly instead of spinning on the same error.
                Err(e) => {
                    tracing::warn!("accept failed: {e}");
                    tokio::time::sleep(Duration::from_millis(20)).await;
                    continue;
                }
            },
            _ = &mut shutdown => break,
        };
        // TCP_NODELAY: a response (or a client's request) written in more than one segment must
        // not wait for the peer's delayed ACK (Nagle + delayed ACK = a ~40 ms stall per request;
        // that was half of the single-client latency once measured).
        if let Err(e) = tcp.set_nodelay(true) {
            tracing::debug!("cannot set TCP_NODELAY on an accepted connection: {e}");
        }
        let Ok(permit) = slots.clone().try_acquire_owned() else {
            metrics::counter!("vloc_http_connections_refused_total").increment(1);
            tokio::spawn(refuse(tcp, limits.max_connections));
            continue;
        };
        let svc = hyper_util::service::TowerToHyperService::new(app.clone());
        let watcher = graceful.watcher();
        let read_timeout = limits.read_timeout;
        tokio::spawn(async move {
            let mut b = hyper::server::conn::http1::Builder::new();
            // The head-read timer runs from the first byte wait of each request, so it also
            // closes a keep-alive connection left idle that long.
            b.timer(TokioTimer::new()).header_read_timeout(read_timeout);
            // A client that shuts its write side after sending a request still gets the answer
            // (by default hyper drops the connection at the read EOF, answer unsent).
            b.half_close(true);
            let conn = b.serve_connection(TokioIo::new(tcp), svc);
            if let Err(e) = watcher.watch(conn).await {
                tracing::trace!("connection ended: {e}");
            }
            drop(permit);
        });
    }
    drop(listener);
    graceful.shutdown().await;
    Ok(())
}

/// Answer a connection over the cap with 503 and the envelope, then close it. The request is
/// read first (briefly, bounded) so that closing does not reset the connection under a client
/// still sending, which would lose the answer.
async fn refuse(mut tcp: tokio::net::TcpStream, cap: usize) {
    let mut buf = [0u8; 8192];
    let _ = tokio::time::timeout(Duration::from_millis(200), tcp.read(&mut buf)).await;
    let body = serde_json::to_string(&ErrorEnvelope {
        error: ErrorBody { code: "unavailable", message: format!("too many open connections (the limit is {cap}): retry later") },
    })
    .expect("the envelope serialises");
    let head = format!(
        "HTTP/1.1 503 Service Unavailable\r\ncontent-type: application/json\r\ncontent-length: {}\r\nconnection: close\r\nretry-after: 1\r\n\r\n",
        body.len()
    );
    let _ = tokio::time::timeout(Duration::from_secs(2), async {
        tcp.write_all(head.as_bytes()).await?;
        tcp.write_all(body.as_bytes()).await?;
        tcp.shutdown().await
    })
    .await;
    // Drain what the client still sends for a moment, so the close is a FIN, not a reset.
    let _ = tokio::time::timeout(Duration::from_millis(200), async {
        while matches!(tcp.read(&mut buf).await, Ok(n) if n > 0) {}
    })
    .await;
}
