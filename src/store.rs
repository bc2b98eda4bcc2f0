//! Capture storage: one directory per capture under the data directory (raw frames plus a
//! `stack.toml`, so any capture re-runs offline with `focusd reconstruct`; results beside
//! them) and an SQLite index of captures and their state. Writes are atomic (temporary file,
//! fsync, rename), so a crash leaves whole files or none.

use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::{SystemTime, UNIX_EPOCH};

use rusqlite::{params, Connection, OptionalExtension};
use serde::{Deserialize, Serialize};
use thiserror::Error;
use uuid::Uuid;

use crate::imageio;

/// Name of the SQLite index inside the data directory.
pub const INDEX_FILE: &str = "index.sqlite3";
/// Sub-directory holding one directory per capture.
pub const CAPTURES_DIR: &str = "captures";

#[derive(Debug, Error)]
pub enum StoreError {
    #[error("index {path}: {source}")]
    Db {
        path: PathBuf,
        #[source]
        source: rusqlite::Error,
    },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    Write(#[from] imageio::ImageIoError),
    #[error("capture id {0:?} is not a valid id")]
    BadId(String),
    #[error("capture {0} not found")]
    NotFound(String),
    #[error("file name {0:?} is not allowed in a capture directory")]
    BadName(String),
    #[error("store lock poisoned")]
    Poisoned,
    #[error("capture {id} is {from}: it cannot become {to}")]
    Transition {
        id: String,
        from: CaptureState,
        to: CaptureState,
    },
    #[error("data directory {path} is in use by another focusd{}", holder.map(|p| format!(" (pid {p})")).unwrap_or_default())]
    Locked { path: PathBuf, holder: Option<u32> },
}

/// A capture's life: queued → acquiring → processing → done, or failed / cancelled.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CaptureState {
    Queued,
    Acquiring,
    Processing,
    Done,
    Failed,
    Cancelled,
}

impl CaptureState {
    pub fn as_str(self) -> &'static str {
        match self {
            CaptureState::Queued => "queued",
            CaptureState::Acquiring => "acquiring",
            CaptureState::Processing => "processing",
            CaptureState::Done => "done",
            CaptureState::Failed => "failed",
            CaptureState::Cancelled => "cancelled",
        }
    }

    fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "queued" => CaptureState::Queued,
            "acquiring" => CaptureState::Acquiring,
            "processing" => CaptureState::Processing,
            "done" => CaptureState::Done,
            "failed" => CaptureState::Failed,
            "cancelled" => CaptureState::Cancelled,
            _ => return None,
        })
    }

    /// No further transitions.
    pub fn is_final(self) -> bool {
        matches!(
            self,
            CaptureState::Done | CaptureState::Failed | CaptureState::Cancelled
        )
    }

    /// The one place the capture life cycle is decided: forward along queued → acquiring →
    /// processing → done, or to failed / cancelled from any state not yet final. Nothing
    /// leaves a final state (no done after cancelled, no failed after done).
    pub fn may_become(self, next: CaptureState) -> bool {
        use CaptureState::*;
        match (self, next) {
            (s, _) if s.is_final() => false,
            (_, Failed | Cancelled) => true,
            (Queued, Acquiring) | (Acquiring, Processing) | (Processing, Done) => true,
            // A restart re-queues a complete stack's reconstruction from `queued`.
            (Queued, Processing) => true,
            _ => false,
        }
    }

    const ALL: [CaptureState; 6] = [
        CaptureState::Queued,
        CaptureState::Acquiring,
        CaptureState::Processing,
        CaptureState::Done,
        CaptureState::Failed,
        CaptureState::Cancelled,
    ];
}

impl std::fmt::Display for CaptureState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A validated capture id (UUID v7: time-ordered, so ids sort by creation).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct CaptureId(Uuid);

impl CaptureId {
    pub fn new() -> Self {
        Self(Uuid::now_v7())
    }
    /// Accepts only the canonical hyphenated form, so an id can never spell a path.
    pub fn parse(s: &str) -> Result<Self, StoreError> {
        let u = Uuid::try_parse(s).map_err(|_| StoreError::BadId(s.to_string()))?;
        if u.hyphenated().to_string() != s {
            return Err(StoreError::BadId(s.to_string()));
        }
        Ok(Self(u))
    }
}

impl Default for CaptureId {
    fn default() -> Self {
        Self::new()
    }
}

impl std::fmt::Display for CaptureId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.0.hyphenated().fmt(f)
    }
}

impl TryFrom<String> for CaptureId {
    type Error = StoreError;
    fn try_from(s: String) -> Result<Self, StoreError> {
        Self::parse(&s)
    }
}

impl From<CaptureId> for String {
    fn from(id: CaptureId) -> String {
        id.to_string()
    }
}

/// One row of the index.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CaptureRecord {
    pub id: CaptureId,
    pub state: CaptureState,
    pub created_unix_ms: i64,
    pub updated_unix_ms: i64,
    /// The trigger request, as JSON text.
    pub request: String,
    pub idempotency_key: Option<String>,
    pub error: Option<String>,
    pub frames_done: u32,
    pub frames_total: u32,
    pub stage: String,
    pub bytes: u64,
}

/// The store: a data directory and its index.
pub struct Store {
    root: PathBuf,
    db: Mutex<Connection>,
    /// The exclusive lock on the data directory, held while the store is open.
    _lock: std::fs::File,
}

/// Name of the lock file in the data directory: held (`flock`) by the process that owns it.
pub const LOCK_FILE: &str = "focusd.lock";

/// Take the data directory's exclusive lock (before anything reads or repairs its index), and
/// write our pid into the lock file for whoever finds it taken.
fn lock_data_dir(root: &Path) -> Result<std::fs::File, StoreError> {
    use std::io::{Read, Seek, Write};
    let path = root.join(LOCK_FILE);
    let io = |source| StoreError::Io {
        path: path.clone(),
        source,
    };
    let mut file = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .map_err(io)?;
    match file.try_lock() {
        Ok(()) => {}
        Err(std::fs::TryLockError::WouldBlock) => {
            let mut text = String::new();
            // Unreadable: the holder's pid is then unknown, which the error says.
            file.read_to_string(&mut text).ok();
            return Err(StoreError::Locked {
                path: root.to_path_buf(),
                holder: text.trim().parse().ok(),
            });
        }
        Err(std::fs::TryLockError::Error(e)) => return Err(io(e)),
    }
    file.set_len(0).map_err(io)?;
    file.rewind().map_err(io)?;
    writeln!(file, "{}", std::process::id()).map_err(io)?;
    Ok(file)
}

fn now_ms() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_millis() as i64)
        .unwrap_or(0)
}

const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS captures (
    id TEXT PRIMARY KEY,
    state TEXT NOT NULL,
    created_unix_ms INTEGER NOT NULL,
    updated_unix_ms INTEGER NOT NULL,
    request TEXT NOT NULL,
    idempotency_key TEXT UNIQUE,
    error TEXT,
    frames_done INTEGER NOT NULL DEFAULT 0,
    frames_total INTEGER NOT NULL DEFAULT 0,
    stage TEXT NOT NULL DEFAULT '',
    bytes INTEGER NOT NULL DEFAULT 0
);
CREATE INDEX IF NOT EXISTS captures_created ON captures (created_unix_ms DESC, id DESC);
";

impl Store {
    /// Open (creating if needed) the data directory and its index.
    pub fn open(root: &Path) -> Result<Self, StoreError> {
        let captures = root.join(CAPTURES_DIR);
        std::fs::create_dir_all(&captures).map_err(|source| StoreError::Io {
            path: captures.clone(),
            source,
        })?;
        let lock = lock_data_dir(root)?;
        let path = root.join(INDEX_FILE);
        let db_err = |source| StoreError::Db {
            path: path.clone(),
            source,
        };
        let conn = Connection::open(&path).map_err(db_err)?;
        conn.pragma_update(None, "journal_mode", "WAL")
            .map_err(db_err)?;
        conn.pragma_update(None, "synchronous", "FULL")
            .map_err(db_err)?;
        conn.busy_timeout(std::time::Duration::from_secs(5))
            .map_err(db_err)?;
        conn.execute_batch(SCHEMA).map_err(db_err)?;
        Ok(Self {
            root: root.to_path_buf(),
            db: Mutex::new(conn),
            _lock: lock,
        })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    fn with_db<T>(
        &self,
        f: impl FnOnce(&Connection) -> rusqlite::Result<T>,
    ) -> Result<T, StoreError> {
        let conn = self.db.lock().map_err(|_| StoreError::Poisoned)?;
        f(&conn).map_err(|source| StoreError::Db {
            path: self.root.join(INDEX_FILE),
            source,
        })
    }

    /// The directory of a capture (it exists once the capture is created).
    pub fn capture_dir(&self, id: CaptureId) -> PathBuf {
        self.root.join(CAPTURES_DIR).join(id.to_string())
    }

    /// Create a queued capture. With an idempotency key already used, returns the existing
    /// capture instead (and `false`).
    pub fn create(
        &self,
        request_json: &str,
        idempotency_key: Option<&str>,
        frames_total: u32,
    ) -> Result<(CaptureRecord, bool), StoreError> {
        if let Some(key) = idempotency_key {
            if let Some(existing) = self.find_by_key(key)? {
                return Ok((existing, false));
            }
        }
        let id = CaptureId::new();
        let dir = self.capture_dir(id);
        std::fs::create_dir_all(&dir).map_err(|source| StoreError::Io {
            path: dir.clone(),
            source,
        })?;
        let now = now_ms();
        let inserted = self.with_db(|db| {
            db.execute(
                "INSERT INTO captures (id, state, created_unix_ms, updated_unix_ms, request,
                 idempotency_key, frames_total) VALUES (?1, 'queued', ?2, ?2, ?3, ?4, ?5)",
                params![
                    id.to_string(),
                    now,
                    request_json,
                    idempotency_key,
                    frames_total
                ],
            )
        });
        if let Err(e) = inserted {
            // No row, no directory (a full disk must not leave orphans behind).
            if let Err(e) = std::fs::remove_dir_all(&dir) {
                tracing::warn!(error = %e, dir = %dir.display(), "an unindexed capture directory is left behind (removed at the next start)");
            }
            // A request with the same key inserted between our look-up and our insert (the
            // key is UNIQUE, so one wins): answer with its capture, as for any repeat.
            if let Some(key) = idempotency_key {
                if let Ok(Some(existing)) = self.find_by_key(key) {
                    return Ok((existing, false));
                }
            }
            return Err(e);
        }
        Ok((self.get(id)?, true))
    }

    /// The capture created with this idempotency key, if any (creates nothing).
    pub fn find_by_key(&self, key: &str) -> Result<Option<CaptureRecord>, StoreError> {
        let id: Option<String> = self.with_db(|db| {
            db.query_row(
                "SELECT id FROM captures WHERE idempotency_key = ?1",
                [key],
                |r| r.get(0),
            )
            .optional()
        })?;
        match id {
            Some(id) => Ok(Some(self.get(CaptureId::parse(&id)?)?)),
            None => Ok(None),
        }
    }

    pub fn get(&self, id: CaptureId) -> Result<CaptureRecord, StoreError> {
        self.with_db(|db| {
            db.query_row(
                "SELECT id, state, created_unix_ms, updated_unix_ms, request, idempotency_key,
                 error, frames_done, frames_total, stage, bytes FROM captures WHERE id = ?1",
                [id.to_string()],
                row_to_record,
            )
            .optional()
        })?
        .ok_or_else(|| StoreError::NotFound(id.to_string()))
    }

    /// Captures newest first; `before`: continue after this id (paging cursor).
    pub fn list(
        &self,
        limit: usize,
        before: Option<CaptureId>,
    ) -> Result<Vec<CaptureRecord>, StoreError> {
        let limit = limit.clamp(1, 1000) as i64;
        self.with_db(|db| {
            let mut stmt = db.prepare(
                "SELECT id, state, created_unix_ms, updated_unix_ms, request, idempotency_key,
                 error, frames_done, frames_total, stage, bytes FROM captures
                 WHERE (?1 IS NULL OR id < ?1) ORDER BY id DESC LIMIT ?2",
            )?;
            let rows =
                stmt.query_map(params![before.map(|b| b.to_string()), limit], row_to_record)?;
            rows.collect()
        })
    }

    /// Move a capture to `state` (with an error message for `failed`), if its life cycle
    /// allows it ([`CaptureState::may_become`]); checked and applied in one statement, so a
    /// racing cancel and completion cannot both win. A final state also records the bytes the
    /// capture occupies, so retention's byte budget counts a failed or cancelled capture's
    /// partial files like a finished one's.
    pub fn set_state(
        &self,
        id: CaptureId,
        state: CaptureState,
        error: Option<&str>,
    ) -> Result<(), StoreError> {
        // The allowed predecessors are our own constant names: safe to splice into the SQL.
        let from: Vec<String> = CaptureState::ALL
            .iter()
            .filter(|s| s.may_become(state))
            .map(|s| format!("'{}'", s.as_str()))
            .collect();
        let sql = format!(
            "UPDATE captures SET state = ?2, error = ?3, updated_unix_ms = ?4,
                 bytes = COALESCE(?5, bytes)
             WHERE id = ?1 AND state IN ({})",
            from.join(", ")
        );
        let bytes = state
            .is_final()
            .then(|| dir_size(&self.capture_dir(id)) as i64);
        let n = self.with_db(|db| {
            db.execute(
                &sql,
                params![id.to_string(), state.as_str(), error, now_ms(), bytes],
            )
        })?;
        if n == 0 {
            let current = self.get(id)?;
            return Err(StoreError::Transition {
                id: id.to_string(),
                from: current.state,
                to: state,
            });
        }
        Ok(())
    }

    pub fn set_progress(
        &self,
        id: CaptureId,
        frames_done: u32,
        stage: &str,
    ) -> Result<(), StoreError> {
        self.with_db(|db| {
            db.execute(
                "UPDATE captures SET frames_done = ?2, stage = ?3, updated_unix_ms = ?4 WHERE id = ?1",
                params![id.to_string(), frames_done, stage, now_ms()],
            )
        })?;
        Ok(())
    }

    /// Atomically write `name` (a plain file name, or `sub/name` one level down) into a
    /// capture's directory.
    pub fn write_file(
        &self,
        id: CaptureId,
        name: &str,
        bytes: &[u8],
    ) -> Result<PathBuf, StoreError> {
        let path = self.file_path(id, name)?;
        // The capture's directory is made by `create` only: a late write for a deleted
        // capture must not bring it back as an orphan.
        if !self.capture_dir(id).is_dir() {
            return Err(StoreError::NotFound(id.to_string()));
        }
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent).map_err(|source| StoreError::Io {
                path: parent.to_path_buf(),
                source,
            })?;
        }
        imageio::write_file_atomic(&path, bytes)?;
        Ok(path)
    }

    /// The path of a file inside a capture directory; names that could leave it are refused.
    pub fn file_path(&self, id: CaptureId, name: &str) -> Result<PathBuf, StoreError> {
        let parts: Vec<&str> = name.split('/').collect();
        let ok = !name.is_empty()
            && parts.len() <= 3
            && parts.iter().all(|p| {
                !p.is_empty()
                    && *p != "."
                    && *p != ".."
                    && !p.starts_with('.')
                    && p.chars()
                        .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.'))
            });
        if !ok {
            return Err(StoreError::BadName(name.to_string()));
        }
        Ok(self.capture_dir(id).join(name))
    }

    /// Delete a capture's files and its index row.
    pub fn delete(&self, id: CaptureId) -> Result<(), StoreError> {
        let dir = self.capture_dir(id);
        remove_capture_dir(&dir).map_err(|source| StoreError::Io { path: dir, source })?;
        let n =
            self.with_db(|db| db.execute("DELETE FROM captures WHERE id = ?1", [id.to_string()]))?;
        if n == 0 {
            return Err(StoreError::NotFound(id.to_string()));
        }
        Ok(())
    }

    /// Record the bytes a capture occupies on disk (for retention).
    pub fn update_size(&self, id: CaptureId) -> Result<u64, StoreError> {
        let bytes = dir_size(&self.capture_dir(id));
        self.with_db(|db| {
            db.execute(
                "UPDATE captures SET bytes = ?2 WHERE id = ?1",
                params![id.to_string(), bytes as i64],
            )
        })?;
        Ok(bytes)
    }

    /// After a restart: captures left `acquiring` are failed (their stack is incomplete);
    /// those left `processing` are re-queued for processing when their stack is complete
    /// (returned), else failed. Nothing is left unmarked.
    pub fn recover(&self) -> Result<Vec<CaptureId>, StoreError> {
        let open: Vec<(String, String)> = self.with_db(|db| {
            let mut stmt = db.prepare(
                "SELECT id, state FROM captures WHERE state IN ('acquiring', 'processing')",
            )?;
            let rows = stmt.query_map([], |r| Ok((r.get(0)?, r.get(1)?)))?;
            rows.collect()
        })?;
        let mut requeue = Vec::new();
        for (id, state) in open {
            let id = CaptureId::parse(&id)?;
            if state == "processing" && crate::stack::Stack::open(&self.capture_dir(id)).is_ok() {
                self.set_progress(id, 0, "requeued after restart")?;
                requeue.push(id);
            } else {
                self.set_state(
                    id,
                    CaptureState::Failed,
                    Some(&format!(
                        "focusd stopped while the capture was {state}; the stack is incomplete"
                    )),
                )?;
            }
        }
        Ok(requeue)
    }

    /// The entries of the captures directory whose names are capture ids (anything else
    /// there is not ours to judge).
    fn capture_entries(&self) -> Result<Vec<(CaptureId, PathBuf)>, StoreError> {
        let dir = self.root.join(CAPTURES_DIR);
        let entries = std::fs::read_dir(&dir).map_err(|source| StoreError::Io {
            path: dir.clone(),
            source,
        })?;
        Ok(entries
            .flatten()
            .filter_map(|e| {
                let id = CaptureId::parse(e.file_name().to_str()?).ok()?;
                Some((id, e.path()))
            })
            .collect())
    }

    /// Remove capture directories that have no index row (left by a crash between a
    /// delete's two steps, or by older versions); returns what was removed. Names that are not
    /// capture ids are not ours to judge and stay.
    pub fn reclaim_orphans(&self) -> Result<Vec<PathBuf>, StoreError> {
        let mut removed = Vec::new();
        for (id, path) in self.capture_entries()? {
            if matches!(self.get(id), Err(StoreError::NotFound(_))) {
                std::fs::remove_dir_all(&path).map_err(|source| StoreError::Io {
                    path: path.clone(),
                    source,
                })?;
                removed.push(path);
            }
        }
        Ok(removed)
    }

    /// Remove the temporary files an interrupted atomic write leaves (`.NAME.tmp-PID`, see
    /// [`imageio::write_file_atomic`]) in every capture directory and its subdirectories;
    /// returns what was removed. Only safe while no other process writes there: the data
    /// directory's lock, held before this runs, guarantees that.
    pub fn remove_temporaries(&self) -> Result<Vec<PathBuf>, StoreError> {
        let mut removed = Vec::new();
        let mut pending: Vec<(PathBuf, usize)> = self
            .capture_entries()?
            .into_iter()
            .filter(|(_, path)| std::fs::symlink_metadata(path).is_ok_and(|m| m.is_dir()))
            .map(|(_, path)| (path, 0))
            .collect();
        while let Some((dir, depth)) = pending.pop() {
            for entry in std::fs::read_dir(&dir).into_iter().flatten().flatten() {
                let Ok(kind) = entry.file_type() else {
                    continue;
                };
                let path = entry.path();
                if kind.is_dir() && depth < 2 {
                    pending.push((path, depth + 1));
                } else if kind.is_file() && is_temporary(&entry.file_name()) {
                    std::fs::remove_file(&path).map_err(|source| StoreError::Io {
                        path: path.clone(),
                        source,
                    })?;
                    removed.push(path);
                }
            }
        }
        removed.sort();
        Ok(removed)
    }

    /// Delete the oldest finished captures until at most `max_captures` (0: any number) and
    /// `max_bytes` (0: any size) remain. Returns the deleted ids.
    pub fn enforce_retention(
        &self,
        max_captures: usize,
        max_bytes: u64,
    ) -> Result<Vec<CaptureId>, StoreError> {
        let rows: Vec<(String, String, i64)> = self.with_db(|db| {
            let mut stmt = db.prepare("SELECT id, state, bytes FROM captures ORDER BY id ASC")?;
            let rows = stmt.query_map([], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?)))?;
            rows.collect()
        })?;
        let mut count = rows.len();
        let mut bytes: u64 = rows.iter().map(|r| r.2.max(0) as u64).sum();
        let mut deleted = Vec::new();
        for (id, state, size) in rows {
            let over =
                (max_captures > 0 && count > max_captures) || (max_bytes > 0 && bytes > max_bytes);
            if !over {
                break;
            }
            let finished = CaptureState::parse(&state).is_some_and(CaptureState::is_final);
            if !finished {
                continue;
            }
            let id = CaptureId::parse(&id)?;
            self.delete(id)?;
            count -= 1;
            bytes = bytes.saturating_sub(size.max(0) as u64);
            deleted.push(id);
        }
        Ok(deleted)
    }
}

fn row_to_record(r: &rusqlite::Row<'_>) -> rusqlite::Result<CaptureRecord> {
    let id: String = r.get(0)?;
    let state: String = r.get(1)?;
    let bad = |what: String| {
        rusqlite::Error::FromSqlConversionFailure(0, rusqlite::types::Type::Text, what.into())
    };
    Ok(CaptureRecord {
        id: CaptureId::parse(&id).map_err(|e| bad(e.to_string()))?,
        state: CaptureState::parse(&state)
            .ok_or_else(|| bad(format!("unknown state {state:?}")))?,
        created_unix_ms: r.get(2)?,
        updated_unix_ms: r.get(3)?,
        request: r.get(4)?,
        idempotency_key: r.get(5)?,
        error: r.get(6)?,
        frames_done: r.get(7)?,
        frames_total: r.get(8)?,
        stage: r.get(9)?,
        bytes: r.get::<_, i64>(10)?.max(0) as u64,
    })
}

/// A name [`imageio::write_file_atomic`] gives its temporary file: `.NAME.tmp-PID`.
fn is_temporary(name: &std::ffi::OsStr) -> bool {
    name.to_str().is_some_and(|n| {
        n.starts_with('.')
            && n.rsplit_once(".tmp-")
                .is_some_and(|(_, pid)| !pid.is_empty() && pid.bytes().all(|b| b.is_ascii_digit()))
    })
}

fn dir_size(dir: &Path) -> u64 {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return 0;
    };
    entries
        .filter_map(Result::ok)
        .map(|e| match e.metadata() {
            Ok(m) if m.is_dir() => dir_size(&e.path()),
            Ok(m) => m.len(),
            Err(_) => 0,
        })
        .sum()
}

/// Remove a capture's folder, if it exists. A capture deleted while it is still acquiring has
/// its frame store writing into the folder: a file that lands after `remove_dir_all` listed
/// the folder leaves it "not empty" (a schemathesis run in CI hit it), so a few tries are made
/// before that is an error.
fn remove_capture_dir(dir: &Path) -> std::io::Result<()> {
    const TRIES: u32 = 5;
    for attempt in 1..=TRIES {
        match std::fs::remove_dir_all(dir) {
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
            Err(e) if e.kind() == std::io::ErrorKind::DirectoryNotEmpty && attempt < TRIES => {
                std::thread::sleep(std::time::Duration::from_millis(20));
            }
            r => return r,
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_are_validated_and_cannot_spell_paths() {
        let id = CaptureId::new();
        assert_eq!(CaptureId::parse(&id.to_string()).unwrap(), id);
        for bad in [
            "",
            "../etc",
            "0190d1b2-0000-7000-8000-00000000000",
            "0190D1B2-0000-7000-8000-000000000000",
            "0190d1b200007000800000000000000a",
        ] {
            assert!(CaptureId::parse(bad).is_err(), "{bad}");
        }
    }

    /// Take a queued capture forward to `to` through the states before it.
    fn walk(store: &Store, id: CaptureId, to: CaptureState) {
        use CaptureState::*;
        for s in [Acquiring, Processing, Done] {
            store.set_state(id, s, None).unwrap();
            if s == to {
                return;
            }
        }
        panic!("walk to {to}");
    }

    #[test]
    fn the_life_cycle_refuses_to_leave_a_final_state() {
        use CaptureState::*;
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        // Cancelled while reconstructing: the completion that comes after is refused.
        let (c, _) = store.create("{}", None, 3).unwrap();
        store.set_state(c.id, Acquiring, None).unwrap();
        store.set_state(c.id, Processing, None).unwrap();
        store
            .set_state(c.id, Cancelled, Some("cancelled by request"))
            .unwrap();
        let refused = store.set_state(c.id, Done, None).unwrap_err();
        assert!(
            matches!(
                refused,
                StoreError::Transition {
                    from: Cancelled,
                    to: Done,
                    ..
                }
            ),
            "{refused}"
        );
        assert!(store.set_state(c.id, Failed, Some("late")).is_err());
        let got = store.get(c.id).unwrap();
        assert_eq!(
            (got.state, got.error.as_deref()),
            (Cancelled, Some("cancelled by request"))
        );
        // Done stays done; nothing skips a stage; unknown ids are not found.
        let (d, _) = store.create("{}", None, 3).unwrap();
        assert!(store.set_state(d.id, Done, None).is_err());
        walk(&store, d.id, Done);
        assert!(store.set_state(d.id, Failed, Some("x")).is_err());
        assert!(store.set_state(d.id, Cancelled, None).is_err());
        assert_eq!(store.get(d.id).unwrap().state, Done);
        assert!(matches!(
            store.set_state(CaptureId::new(), Failed, None),
            Err(StoreError::NotFound(_))
        ));
        // The table agrees with the SQL: every pair, against a fresh capture in `from`.
        for from in CaptureState::ALL {
            for to in CaptureState::ALL {
                let expected = match (from, to) {
                    (Done | Failed | Cancelled, _) => false,
                    (_, Failed | Cancelled) => true,
                    (Queued, Acquiring | Processing) => true,
                    (Acquiring, Processing) | (Processing, Done) => true,
                    _ => false,
                };
                assert_eq!(from.may_become(to), expected, "{from} -> {to}");
            }
        }
    }

    #[test]
    fn a_second_store_on_the_same_directory_is_refused_naming_the_holder() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let (c, _) = store.create("{}", None, 3).unwrap();
        store
            .set_state(c.id, CaptureState::Acquiring, None)
            .unwrap();
        match Store::open(dir.path()) {
            Err(StoreError::Locked { holder, .. }) => {
                assert_eq!(holder, Some(std::process::id()))
            }
            Err(e) => panic!("wrong error: {e}"),
            Ok(_) => panic!("a second store opened a locked directory"),
        }
        // Nothing was repaired behind the holder's back; once it closes, the next may open.
        assert_eq!(store.get(c.id).unwrap().state, CaptureState::Acquiring);
        drop(store);
        let again = Store::open(dir.path()).unwrap();
        assert_eq!(again.get(c.id).unwrap().state, CaptureState::Acquiring);
    }

    #[test]
    fn a_deleted_capture_is_not_recreated_and_orphans_are_reclaimed() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let (c, _) = store.create("{}", None, 3).unwrap();
        store.write_file(c.id, "frame_00.png", b"x").unwrap();
        store.delete(c.id).unwrap();
        assert!(matches!(
            store.write_file(c.id, "frame_01.png", b"late"),
            Err(StoreError::NotFound(_))
        ));
        assert!(!store.capture_dir(c.id).exists());
        // A directory without a row (a crash between delete's two steps), a live capture and
        // a foreign name: only the first goes.
        let orphan = store.capture_dir(CaptureId::new());
        std::fs::create_dir_all(&orphan).unwrap();
        std::fs::write(orphan.join("frame_00.png"), b"x").unwrap();
        let foreign = dir.path().join(CAPTURES_DIR).join("notes");
        std::fs::create_dir_all(&foreign).unwrap();
        let (live, _) = store.create("{}", None, 3).unwrap();
        assert_eq!(store.reclaim_orphans().unwrap(), vec![orphan.clone()]);
        assert!(!orphan.exists() && foreign.exists() && store.capture_dir(live.id).exists());
    }

    #[test]
    fn create_get_list_state_and_idempotency() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let (a, new_a) = store.create("{\"frames\":3}", Some("key-1"), 3).unwrap();
        assert!(new_a && a.state == CaptureState::Queued);
        let (again, new_again) = store.create("{\"frames\":3}", Some("key-1"), 3).unwrap();
        assert!(!new_again);
        assert_eq!(again.id, a.id);
        let (b, _) = store.create("{}", None, 5).unwrap();
        let list = store.list(10, None).unwrap();
        assert_eq!(
            list.iter().map(|r| r.id).collect::<Vec<_>>(),
            vec![b.id, a.id]
        );
        assert_eq!(store.list(10, Some(b.id)).unwrap()[0].id, a.id);
        store.set_progress(b.id, 2, "acquiring").unwrap();
        store
            .set_state(b.id, CaptureState::Failed, Some("servo stalled"))
            .unwrap();
        let got = store.get(b.id).unwrap();
        assert_eq!(
            (got.state, got.frames_done, got.error.as_deref()),
            (CaptureState::Failed, 2, Some("servo stalled"))
        );
        // The index persists across reopening.
        drop(store);
        let store = Store::open(dir.path()).unwrap();
        assert_eq!(
            store.get(a.id).unwrap().idempotency_key.as_deref(),
            Some("key-1")
        );
        assert!(matches!(
            store.get(CaptureId::new()),
            Err(StoreError::NotFound(_))
        ));
    }

    #[test]
    fn files_stay_inside_the_capture_directory() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let (c, _) = store.create("{}", None, 3).unwrap();
        let p = store
            .write_file(c.id, "targets/0/cloud.ply", b"ply")
            .unwrap();
        assert!(p.starts_with(store.capture_dir(c.id)));
        assert_eq!(std::fs::read(&p).unwrap(), b"ply");
        for bad in [
            "../x",
            "/etc/passwd",
            "a/../../b",
            ".hidden",
            "",
            "a//b",
            "a\\b",
        ] {
            assert!(store.write_file(c.id, bad, b"x").is_err(), "{bad}");
        }
    }

    #[test]
    fn recovery_fails_partial_captures_and_requeues_complete_stacks() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let (acq, _) = store.create("{}", None, 3).unwrap();
        store
            .set_state(acq.id, CaptureState::Acquiring, None)
            .unwrap();
        let (proc_ok, _) = store.create("{}", None, 3).unwrap();
        store
            .set_state(proc_ok.id, CaptureState::Processing, None)
            .unwrap();
        // A complete stack for proc_ok.
        let sdir = store.capture_dir(proc_ok.id);
        let mut frames = Vec::new();
        for i in 0..3 {
            let name = format!("frame_{i:02}.png");
            let img = imageio::Image::from_u8(4, 3, 1, vec![i as u8; 12]).unwrap();
            imageio::write_png(&sdir.join(&name), &img).unwrap();
            frames.push(crate::stack::FrameManifest {
                file: name.into(),
                focus_distance_m: Some(1.0 + i as f64),
                focus_index: None,
                scale: None,
                lens_position_steps: None,
                exposure_us: None,
                gain_db: None,
            });
        }
        crate::stack::Manifest {
            schema: 1,
            camera: crate::stack::CameraManifest {
                width_px: 4,
                height_px: 3,
                pixel_pitch_um: 4.54,
                focal_length_mm: 25.0,
                f_number: 1.6,
                principal_point_px: None,
            },
            truth: None,
            frames,
        }
        .write(&sdir)
        .unwrap();
        let (proc_bad, _) = store.create("{}", None, 3).unwrap();
        store
            .set_state(proc_bad.id, CaptureState::Processing, None)
            .unwrap();
        let (done, _) = store.create("{}", None, 3).unwrap();
        walk(&store, done.id, CaptureState::Done);

        let requeued = store.recover().unwrap();
        assert_eq!(requeued, vec![proc_ok.id]);
        assert_eq!(store.get(acq.id).unwrap().state, CaptureState::Failed);
        assert!(store
            .get(acq.id)
            .unwrap()
            .error
            .unwrap()
            .contains("acquiring"));
        assert_eq!(store.get(proc_bad.id).unwrap().state, CaptureState::Failed);
        assert_eq!(store.get(done.id).unwrap().state, CaptureState::Done);
    }

    #[test]
    fn retention_deletes_oldest_finished_first() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let mut ids = Vec::new();
        for i in 0..4 {
            let (c, _) = store.create("{}", None, 3).unwrap();
            store
                .write_file(c.id, "blob.bin", &vec![0u8; 1000])
                .unwrap();
            store.update_size(c.id).unwrap();
            let state = if i == 0 {
                CaptureState::Acquiring
            } else {
                CaptureState::Done
            };
            walk(&store, c.id, state);
            ids.push(c.id);
        }
        // The oldest is still acquiring: it is skipped; the next oldest goes.
        assert_eq!(store.enforce_retention(3, 0).unwrap(), vec![ids[1]]);
        assert!(!store.capture_dir(ids[1]).exists());
        assert_eq!(store.enforce_retention(0, 2500).unwrap(), vec![ids[2]]);
        assert_eq!(store.list(10, None).unwrap().len(), 2);
    }

    #[test]
    fn failed_and_cancelled_captures_count_their_partial_files_for_retention() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let partial = |store: &Store| {
            let (c, _) = store.create("{}", None, 3).unwrap();
            store
                .set_state(c.id, CaptureState::Acquiring, None)
                .unwrap();
            store
                .write_file(c.id, "frame_00.png", &vec![0u8; 1000])
                .unwrap();
            c.id
        };
        // Failed by the daemon, cancelled by a client, failed by recovery after a crash: each
        // counts the 1000 bytes it left (the directory's size, with the manifest if any).
        let failed = partial(&store);
        store
            .set_state(failed, CaptureState::Failed, Some("servo"))
            .unwrap();
        let cancelled = partial(&store);
        store
            .set_state(cancelled, CaptureState::Cancelled, None)
            .unwrap();
        let crashed = partial(&store);
        assert_eq!(store.get(crashed).unwrap().bytes, 0, "not final yet");
        store.recover().unwrap();
        for id in [failed, cancelled, crashed] {
            let r = store.get(id).unwrap();
            assert!(r.state.is_final() && r.bytes >= 1000, "{r:?}");
        }
        // So a byte budget reclaims them, oldest first.
        assert_eq!(store.enforce_retention(0, 2500).unwrap(), vec![failed]);
        assert_eq!(
            store.enforce_retention(0, 500).unwrap(),
            vec![cancelled, crashed]
        );
    }

    #[test]
    fn concurrent_creates_with_one_idempotency_key_make_one_capture() {
        let dir = tempfile::tempdir().unwrap();
        let store = std::sync::Arc::new(Store::open(dir.path()).unwrap());
        let threads = 8;
        for round in 0..40 {
            let key = format!("race-{round}");
            let barrier = std::sync::Arc::new(std::sync::Barrier::new(threads));
            let answers: Vec<(CaptureId, bool)> = (0..threads)
                .map(|_| {
                    let (store, barrier, key) = (store.clone(), barrier.clone(), key.clone());
                    std::thread::spawn(move || {
                        barrier.wait();
                        let (rec, created) = store.create("{}", Some(&key), 3).unwrap();
                        (rec.id, created)
                    })
                })
                .collect::<Vec<_>>()
                .into_iter()
                .map(|t| t.join().unwrap())
                .collect();
            assert_eq!(answers.iter().filter(|a| a.1).count(), 1, "{answers:?}");
            assert!(answers.iter().all(|a| a.0 == answers[0].0), "{answers:?}");
        }
        let dirs = std::fs::read_dir(dir.path().join(CAPTURES_DIR))
            .unwrap()
            .count();
        assert_eq!((dirs, store.list(1000, None).unwrap().len()), (40, 40));
    }

    /// A 1 MiB tmpfs at a fresh directory, unmounted on drop; `None` (the test skips) where
    /// mounting is not allowed (not root, or a container without CAP_SYS_ADMIN).
    struct SmallDisk(tempfile::TempDir);

    impl SmallDisk {
        fn mount() -> Option<SmallDisk> {
            let dir = tempfile::tempdir().ok()?;
            let ok = std::process::Command::new("mount")
                .args(["-t", "tmpfs", "-o", "size=1m", "focusd-test"])
                .arg(dir.path())
                .stderr(std::process::Stdio::null())
                .status()
                .is_ok_and(|s| s.success());
            ok.then_some(SmallDisk(dir))
        }
    }

    impl Drop for SmallDisk {
        fn drop(&mut self) {
            // Best effort: a mount left behind goes with the machine.
            std::process::Command::new("umount")
                .arg(self.0.path())
                .status()
                .ok();
        }
    }

    #[test]
    fn a_full_disk_refuses_a_new_capture_cleanly_and_keeps_what_is_stored() {
        let Some(disk) = SmallDisk::mount() else {
            eprintln!("skipped: cannot mount a tmpfs here (needs root)");
            return;
        };
        let store = Store::open(disk.0.path()).unwrap();
        let (kept, _) = store.create("{}", None, 3).unwrap();
        store.write_file(kept.id, "frame_00.png", b"frame").unwrap();
        // Fill the disk to the last block.
        let filler = disk.0.path().join("filler");
        {
            let mut f = std::fs::File::create(&filler).unwrap();
            let block = vec![0u8; 4096];
            while std::io::Write::write_all(&mut f, &block).is_ok() {}
        }
        let dirs = || {
            std::fs::read_dir(disk.0.path().join(CAPTURES_DIR))
                .unwrap()
                .count()
        };
        let before = dirs();
        let err = store.create("{}", None, 3).unwrap_err();
        assert!(err.to_string().contains("full"), "{err}");
        assert_eq!(dirs(), before, "a refused create left a directory");
        // A write into the stored capture fails too, and leaves no temporary behind.
        assert!(store
            .write_file(kept.id, "frame_01.png", &[0u8; 8192])
            .is_err());
        assert!(store.remove_temporaries().unwrap().is_empty());
        // What was stored before stays readable.
        assert_eq!(store.get(kept.id).unwrap().state, CaptureState::Queued);
        let frame = store.file_path(kept.id, "frame_00.png").unwrap();
        assert_eq!(std::fs::read(frame).unwrap(), b"frame");
        // Space again: creating works again.
        std::fs::remove_file(&filler).unwrap();
        assert!(store.create("{}", None, 3).unwrap().1);
        drop(store);
    }

    #[test]
    fn temporaries_of_interrupted_writes_are_removed_and_nothing_else() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let (c, _) = store.create("{}", None, 3).unwrap();
        let cdir = store.capture_dir(c.id);
        std::fs::create_dir_all(cdir.join("frames")).unwrap();
        let temporaries = [
            cdir.join(".frame_00.png.tmp-4242"),
            cdir.join("frames").join(".0.png.tmp-7"),
        ];
        let kept = [
            cdir.join("frame_00.png"),
            cdir.join(".notes"),
            cdir.join("x.png.tmp-12"),
            cdir.join(".y.tmp-"),
            cdir.join(".z.tmp-12a"),
        ];
        for p in temporaries.iter().chain(&kept) {
            std::fs::write(p, b"x").unwrap();
        }
        // Outside capture directories, nothing is ours to judge.
        let foreign = dir.path().join(CAPTURES_DIR).join("notes");
        std::fs::create_dir_all(&foreign).unwrap();
        std::fs::write(foreign.join(".a.tmp-1"), b"x").unwrap();
        let mut want = temporaries.to_vec();
        want.sort();
        assert_eq!(store.remove_temporaries().unwrap(), want);
        assert!(temporaries.iter().all(|p| !p.exists()));
        assert!(kept.iter().all(|p| p.exists()));
        assert!(foreign.join(".a.tmp-1").exists());
        assert!(store.remove_temporaries().unwrap().is_empty());
    }
}
