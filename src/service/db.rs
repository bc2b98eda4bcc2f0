//! The capture store as the async layer reaches it: every call that touches SQLite or the
//! disk runs through [`blocking`], off the runtime's worker threads, so a slow fsync never
//! stalls the HTTP server, the event stream or a lens move.

use std::path::PathBuf;
use std::sync::Arc;

use crate::store::{CaptureId, CaptureRecord, CaptureState, Store, StoreError};

/// Run blocking work (SQLite, fsync, a file read) from async code. On the daemon's
/// multi-threaded runtime the worker first hands its other tasks to another thread
/// (`block_in_place`); on a current-thread runtime (tests) or outside any runtime, it just
/// runs.
pub fn blocking<T>(f: impl FnOnce() -> T) -> T {
    match tokio::runtime::Handle::try_current() {
        Ok(h) if h.runtime_flavor() == tokio::runtime::RuntimeFlavor::MultiThread => {
            tokio::task::block_in_place(f)
        }
        _ => f(),
    }
}

/// [`Store`] with its blocking calls made through [`blocking`].
#[derive(Clone)]
pub struct Db(Arc<Store>);

impl Db {
    pub fn new(store: Arc<Store>) -> Self {
        Db(store)
    }

    /// The store itself, for work already on a blocking thread.
    pub fn store(&self) -> &Arc<Store> {
        &self.0
    }

    /// A capture's directory (a path; no I/O).
    pub fn capture_dir(&self, id: CaptureId) -> PathBuf {
        self.0.capture_dir(id)
    }

    /// A file's path inside a capture directory, names that could leave it refused (no I/O).
    pub fn file_path(&self, id: CaptureId, name: &str) -> Result<PathBuf, StoreError> {
        self.0.file_path(id, name)
    }

    pub fn create(
        &self,
        request_json: &str,
        idempotency_key: Option<&str>,
        frames_total: u32,
    ) -> Result<(CaptureRecord, bool), StoreError> {
        blocking(|| self.0.create(request_json, idempotency_key, frames_total))
    }

    pub fn find_by_key(&self, key: &str) -> Result<Option<CaptureRecord>, StoreError> {
        blocking(|| self.0.find_by_key(key))
    }

    pub fn get(&self, id: CaptureId) -> Result<CaptureRecord, StoreError> {
        blocking(|| self.0.get(id))
    }

    pub fn list(
        &self,
        limit: usize,
        before: Option<CaptureId>,
    ) -> Result<Vec<CaptureRecord>, StoreError> {
        blocking(|| self.0.list(limit, before))
    }

    pub fn set_state(
        &self,
        id: CaptureId,
        state: CaptureState,
        error: Option<&str>,
    ) -> Result<(), StoreError> {
        blocking(|| self.0.set_state(id, state, error))
    }

    pub fn set_progress(
        &self,
        id: CaptureId,
        frames_done: u32,
        stage: &str,
    ) -> Result<(), StoreError> {
        blocking(|| self.0.set_progress(id, frames_done, stage))
    }

    pub fn write_file(
        &self,
        id: CaptureId,
        name: &str,
        bytes: &[u8],
    ) -> Result<PathBuf, StoreError> {
        blocking(|| self.0.write_file(id, name, bytes))
    }

    pub fn delete(&self, id: CaptureId) -> Result<(), StoreError> {
        blocking(|| self.0.delete(id))
    }

    pub fn update_size(&self, id: CaptureId) -> Result<u64, StoreError> {
        blocking(|| self.0.update_size(id))
    }

    pub fn enforce_retention(
        &self,
        max_captures: usize,
        max_bytes: u64,
    ) -> Result<Vec<CaptureId>, StoreError> {
        blocking(|| self.0.enforce_retention(max_captures, max_bytes))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blocking_work_runs_on_every_kind_of_runtime_and_outside_one() {
        assert_eq!(blocking(|| 1), 1);
        let current = tokio::runtime::Builder::new_current_thread()
            .build()
            .unwrap();
        assert_eq!(current.block_on(async { blocking(|| 2) }), 2);
        let multi = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .build()
            .unwrap();
        let from_task = multi.block_on(async { tokio::spawn(async { blocking(|| 3) }).await });
        assert_eq!(from_task.unwrap(), 3);
        let from_pool =
            multi.block_on(async { tokio::task::spawn_blocking(|| blocking(|| 4)).await });
        assert_eq!(from_pool.unwrap(), 4);
    }
}
