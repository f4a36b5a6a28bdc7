//! The replay on disk in proportion to what is new: append-only chunks of [`CHUNK_STEPS`]
//! steps, shared by every checkpoint of a run, plus the open chunk's steps (the "tail") in each
//! checkpoint, as DreamerV3's replay writes it.
//!
//! ```text
//! RUN/replay/chunk-00000003.bin    steps 3072..4096 (immutable once written)
//! RUN/checkpoints/step-N/replay.json       the index: layout, counters, chunks with sizes and
//!                                          SHA-256, the tail
//! RUN/checkpoints/step-N/replay-tail.bin   steps since the last complete chunk
//! ```
//!
//! A checkpoint writes only the chunks completed since the last one and its tail, so its cost
//! follows the new data, not the buffer's capacity. Chunk `c` holds the steps
//! `c * CHUNK_STEPS .. (c + 1) * CHUNK_STEPS` (fewer when older steps had already left the ring
//! when it was written); a chunk no kept checkpoint names is deleted (the ring wrapped past
//! it). Loading reads the chunks the index names, checks each one's size and checksum, and
//! refuses a missing or corrupted one with a message naming it.
//!
//! File layout of a chunk: `OCTCHNK1`, a little-endian `u64` header length, the JSON header
//! (`first_step`, `steps`, the buffer layout), then per array (frames, features, presence,
//! actions, rewards, terminated, life lost, episode ids) the chunk's steps in order.

use super::{Features, Precision, ReplayBuffer, ReplayConfig};
use half::f16;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Steps per chunk file.
pub const CHUNK_STEPS: u64 = 1024;
const MAGIC: &[u8; 8] = b"OCTCHNK1";
pub const INDEX_FORMAT: &str = "octorm-replay";
pub const TAIL_FILE: &str = "replay-tail.bin";
pub const INDEX_FILE: &str = "replay.json";

#[derive(Debug, thiserror::Error)]
pub enum ChunkError {
    #[error("cannot write {}", path.display())]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot read {}", path.display())]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: {why}", path.display())]
    Corrupt { path: PathBuf, why: String },
}

/// One file of the replay, as the index records it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ChunkEntry {
    /// File name (in the run's `replay/` for chunks, in the checkpoint for the tail).
    pub file: String,
    pub first_step: u64,
    pub steps: u64,
    pub bytes: u64,
    pub sha256: String,
}

/// `replay.json`: what a checkpoint's replay is made of.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReplayIndex {
    pub format: String,
    pub capacity: usize,
    pub image_size: usize,
    pub num_objects: usize,
    pub obj_dim: usize,
    pub precision: Precision,
    pub len: usize,
    pub pushed: u64,
    pub episodes: u64,
    pub chunks: Vec<ChunkEntry>,
    pub tail: Option<ChunkEntry>,
}

#[derive(Serialize, Deserialize, PartialEq, Debug)]
#[serde(deny_unknown_fields)]
struct ChunkHeader {
    first_step: u64,
    steps: u64,
    image_size: usize,
    num_objects: usize,
    obj_dim: usize,
    precision: Precision,
}

pub fn sha256_hex(bytes: &[u8]) -> String {
    hex(&Sha256::digest(bytes))
}

/// `bytes` as lowercase hex digits.
pub fn hex(bytes: &[u8]) -> String {
    const DIGITS: &[u8; 16] = b"0123456789abcdef";
    let mut s = String::with_capacity(bytes.len() * 2);
    for &b in bytes {
        s.push(DIGITS[usize::from(b >> 4)] as char);
        s.push(DIGITS[usize::from(b & 15)] as char);
    }
    s
}

fn chunk_name(id: u64) -> String {
    format!("chunk-{id:08}.bin")
}

impl ReplayBuffer {
    /// The oldest step still held, as a step number over the buffer's life.
    pub fn first_held(&self) -> u64 {
        self.pushed - self.len as u64
    }

    /// Serialises steps `first..first + steps` (step numbers over the buffer's life; all still
    /// held).
    fn encode_steps(&self, first: u64, steps: u64) -> Vec<u8> {
        assert!(first >= self.first_held() && first + steps <= self.pushed);
        let c = &self.cfg;
        let header = ChunkHeader {
            first_step: first,
            steps,
            image_size: c.image_size,
            num_objects: c.num_objects,
            obj_dim: c.obj_dim,
            precision: c.precision,
        };
        let json = serde_json::to_vec(&header).expect("header serialises");
        let (fl, k, d) = (3 * c.image_size * c.image_size, c.num_objects, c.obj_dim);
        let mut out = Vec::with_capacity(16 + json.len() + steps as usize * c.bytes_per_step());
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&(json.len() as u64).to_le_bytes());
        out.extend_from_slice(&json);
        let phys: Vec<usize> = (first..first + steps)
            .map(|s| (s % c.capacity as u64) as usize)
            .collect();
        for &i in &phys {
            out.extend_from_slice(&self.frames[i * fl..(i + 1) * fl]);
        }
        for &i in &phys {
            match &self.features {
                Features::F16(v) => v[i * k * d..(i + 1) * k * d]
                    .iter()
                    .for_each(|x| out.extend_from_slice(&x.to_le_bytes())),
                Features::F32(v) => v[i * k * d..(i + 1) * k * d]
                    .iter()
                    .for_each(|x| out.extend_from_slice(&x.to_le_bytes())),
            }
        }
        for &i in &phys {
            out.extend(
                self.presence[i * k..(i + 1) * k]
                    .iter()
                    .map(|&p| u8::from(p)),
            );
        }
        for &i in &phys {
            out.extend_from_slice(&self.actions[i].to_le_bytes());
        }
        for &i in &phys {
            out.extend_from_slice(&self.rewards[i].to_le_bytes());
        }
        for &i in &phys {
            out.push(u8::from(self.terminated[i]));
        }
        for &i in &phys {
            out.push(u8::from(self.life_lost[i]));
        }
        for &i in &phys {
            out.extend_from_slice(&self.episode[i].to_le_bytes());
        }
        out
    }

    /// Writes the steps of a chunk file into their ring slots (steps the buffer no longer
    /// holds are skipped). `bytes` must already be verified against the index.
    fn decode_steps(&mut self, bytes: &[u8], entry: &ChunkEntry) -> Result<(), String> {
        let take = |at: &mut usize, n: usize| -> Result<&[u8], String> {
            let s = bytes
                .get(*at..*at + n)
                .ok_or_else(|| format!("truncated at byte {}", bytes.len()))?;
            *at += n;
            Ok(s)
        };
        let mut at = 0;
        if take(&mut at, 8)? != MAGIC {
            return Err("not an octorm replay chunk".into());
        }
        let n = u64::from_le_bytes(take(&mut at, 8)?.try_into().expect("8 bytes"));
        if n > 1 << 16 {
            return Err(format!("header length {n} is implausible"));
        }
        let h: ChunkHeader =
            serde_json::from_slice(take(&mut at, n as usize)?).map_err(|e| e.to_string())?;
        let c = self.cfg.clone();
        if (h.image_size, h.num_objects, h.obj_dim, h.precision)
            != (c.image_size, c.num_objects, c.obj_dim, c.precision)
            || (h.first_step, h.steps) != (entry.first_step, entry.steps)
        {
            return Err("its header does not match the index".into());
        }
        let steps = h.steps as usize;
        let (fl, k, d) = (3 * c.image_size * c.image_size, c.num_objects, c.obj_dim);
        let feat_bytes = match c.precision {
            Precision::F16 => 2,
            Precision::F32 => 4,
        };
        let expected = at + steps * (fl + k * d * feat_bytes + k + 4 + 4 + 1 + 1 + 8);
        if bytes.len() != expected {
            return Err(format!(
                "{} bytes, but {steps} steps take {expected}",
                bytes.len()
            ));
        }
        let keep: Vec<Option<usize>> = (h.first_step..h.first_step + h.steps)
            .map(|s| (s >= self.first_held()).then_some((s % c.capacity as u64) as usize))
            .collect();
        let frames = take(&mut at, steps * fl)?;
        let feats = take(&mut at, steps * k * d * feat_bytes)?;
        let presence = take(&mut at, steps * k)?;
        let actions = take(&mut at, steps * 4)?;
        let rewards = take(&mut at, steps * 4)?;
        let terminated = take(&mut at, steps)?;
        let life_lost = take(&mut at, steps)?;
        let episode = take(&mut at, steps * 8)?;
        for (j, slot) in keep.iter().enumerate() {
            let Some(i) = *slot else { continue };
            self.frames[i * fl..(i + 1) * fl].copy_from_slice(&frames[j * fl..(j + 1) * fl]);
            let kd = k * d;
            match &mut self.features {
                Features::F16(v) => {
                    let src = &feats[j * kd * 2..(j + 1) * kd * 2];
                    for (o, b) in v[i * kd..(i + 1) * kd].iter_mut().zip(src.chunks_exact(2)) {
                        *o = f16::from_le_bytes([b[0], b[1]]);
                    }
                }
                Features::F32(v) => {
                    let src = &feats[j * kd * 4..(j + 1) * kd * 4];
                    for (o, b) in v[i * kd..(i + 1) * kd].iter_mut().zip(src.chunks_exact(4)) {
                        *o = f32::from_le_bytes(b.try_into().expect("4 bytes"));
                    }
                }
            }
            for (o, &b) in self.presence[i * k..(i + 1) * k]
                .iter_mut()
                .zip(&presence[j * k..(j + 1) * k])
            {
                *o = b != 0;
            }
            self.actions[i] = u32::from_le_bytes(actions[j * 4..j * 4 + 4].try_into().expect("4"));
            self.rewards[i] = f32::from_le_bytes(rewards[j * 4..j * 4 + 4].try_into().expect("4"));
            self.terminated[i] = terminated[j] != 0;
            self.life_lost[i] = life_lost[j] != 0;
            self.episode[i] = u64::from_le_bytes(episode[j * 8..j * 8 + 8].try_into().expect("8"));
        }
        Ok(())
    }
}

/// The run's chunk directory and which chunks it holds.
#[derive(Debug)]
pub struct ChunkStore {
    dir: PathBuf,
    written: BTreeMap<u64, ChunkEntry>,
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<(), ChunkError> {
    use std::io::Write;
    let err = |source| ChunkError::Write {
        path: path.to_path_buf(),
        source,
    };
    // A chunk is complete or absent: written beside its name, then renamed.
    let tmp = path.with_extension("tmp");
    let mut f = std::fs::File::create(&tmp).map_err(err)?;
    f.write_all(bytes).map_err(err)?;
    f.sync_all().map_err(err)?;
    std::fs::rename(&tmp, path).map_err(err)
}

impl ChunkStore {
    /// The store of a run's `replay/` directory; `index` (a resumed checkpoint's) says which
    /// chunks are already on disk.
    pub fn new(dir: PathBuf, index: Option<&ReplayIndex>) -> Self {
        let written = index
            .map(|ix| {
                ix.chunks
                    .iter()
                    .map(|e| (e.first_step / CHUNK_STEPS, e.clone()))
                    .collect()
            })
            .unwrap_or_default();
        Self { dir, written }
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Writes the chunks completed since the last save and the tail (into `checkpoint`), and
    /// returns the index describing the buffer.
    pub fn save(
        &mut self,
        buf: &ReplayBuffer,
        checkpoint: &Path,
    ) -> Result<ReplayIndex, ChunkError> {
        let oldest = buf.first_held();
        let pushed = buf.pushed;
        let complete = pushed / CHUNK_STEPS;
        let mut chunks = Vec::new();
        for id in oldest / CHUNK_STEPS..complete {
            let end = (id + 1) * CHUNK_STEPS;
            let entry = match self.written.get(&id) {
                Some(e) => e.clone(),
                None => {
                    std::fs::create_dir_all(&self.dir).map_err(|source| ChunkError::Write {
                        path: self.dir.clone(),
                        source,
                    })?;
                    let first = (id * CHUNK_STEPS).max(oldest);
                    let bytes = buf.encode_steps(first, end - first);
                    let file = chunk_name(id);
                    write_file(&self.dir.join(&file), &bytes)?;
                    let e = ChunkEntry {
                        file,
                        first_step: first,
                        steps: end - first,
                        bytes: bytes.len() as u64,
                        sha256: sha256_hex(&bytes),
                    };
                    self.written.insert(id, e.clone());
                    e
                }
            };
            chunks.push(entry);
        }
        let tail_first = (complete * CHUNK_STEPS).max(oldest);
        let tail = if pushed > tail_first {
            let bytes = buf.encode_steps(tail_first, pushed - tail_first);
            write_file(&checkpoint.join(TAIL_FILE), &bytes)?;
            Some(ChunkEntry {
                file: TAIL_FILE.into(),
                first_step: tail_first,
                steps: pushed - tail_first,
                bytes: bytes.len() as u64,
                sha256: sha256_hex(&bytes),
            })
        } else {
            None
        };
        let c = buf.config();
        let index = ReplayIndex {
            format: INDEX_FORMAT.into(),
            capacity: c.capacity,
            image_size: c.image_size,
            num_objects: c.num_objects,
            obj_dim: c.obj_dim,
            precision: c.precision,
            len: buf.len,
            pushed,
            episodes: buf.episodes,
            chunks,
            tail,
        };
        let json = serde_json::to_vec_pretty(&index).expect("index serialises");
        write_file(&checkpoint.join(INDEX_FILE), &json)?;
        Ok(index)
    }

    /// Deletes the chunk files that none of `kept` (the indexes of the checkpoints still on
    /// disk) names.
    pub fn remove_unreferenced(&mut self, kept: &[ReplayIndex]) {
        let named: std::collections::BTreeSet<&str> = kept
            .iter()
            .flat_map(|ix| ix.chunks.iter().map(|e| e.file.as_str()))
            .collect();
        self.written.retain(|_, e| named.contains(e.file.as_str()));
        let Ok(entries) = std::fs::read_dir(&self.dir) else {
            return;
        };
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if name.starts_with("chunk-") && !named.contains(name.as_str()) {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
}

/// Reads a checkpoint's `replay.json`.
pub fn read_index(checkpoint: &Path) -> Result<ReplayIndex, ChunkError> {
    let path = checkpoint.join(INDEX_FILE);
    let bytes = std::fs::read(&path).map_err(|source| ChunkError::Read {
        path: path.clone(),
        source,
    })?;
    let ix: ReplayIndex = serde_json::from_slice(&bytes).map_err(|e| ChunkError::Corrupt {
        path: path.clone(),
        why: format!("not a replay index ({e})"),
    })?;
    if ix.format != INDEX_FORMAT {
        return Err(ChunkError::Corrupt {
            path,
            why: format!("format is not \"{INDEX_FORMAT}\""),
        });
    }
    Ok(ix)
}

/// Rebuilds the buffer a checkpoint's index describes, from `chunks_dir` and the checkpoint's
/// tail; `cfg`'s layout must match the index (sampling settings may differ).
pub fn load(
    checkpoint: &Path,
    chunks_dir: &Path,
    cfg: ReplayConfig,
) -> Result<(ReplayBuffer, ReplayIndex), ChunkError> {
    let ix = read_index(checkpoint)?;
    let index_path = checkpoint.join(INDEX_FILE);
    let corrupt = |path: &Path, why: String| ChunkError::Corrupt {
        path: path.to_path_buf(),
        why,
    };
    let stored = (
        ix.capacity,
        ix.image_size,
        ix.num_objects,
        ix.obj_dim,
        ix.precision,
    );
    let want = (
        cfg.capacity,
        cfg.image_size,
        cfg.num_objects,
        cfg.obj_dim,
        cfg.precision,
    );
    if stored != want {
        return Err(corrupt(
            &index_path,
            format!(
                "stored layout (capacity, image size, objects, feature dim, precision) {stored:?} differs from the config's {want:?}"
            ),
        ));
    }
    if ix.len > ix.capacity || ix.len as u64 > ix.pushed || ix.chunks.len() > ix.capacity {
        return Err(corrupt(&index_path, "inconsistent counters".into()));
    }
    let mut buf = ReplayBuffer::new(cfg);
    buf.len = ix.len;
    buf.pushed = ix.pushed;
    buf.episodes = ix.episodes;
    buf.oldest = ((ix.pushed - ix.len as u64) % ix.capacity as u64) as usize;
    // Every held step must come from exactly one file, in order.
    let mut next = buf.first_held();
    let files = ix
        .chunks
        .iter()
        .map(|e| (chunks_dir.join(&e.file), e))
        .chain(ix.tail.iter().map(|e| (checkpoint.join(&e.file), e)));
    for (path, entry) in files {
        // Bounds first: a damaged index must not make the loader allocate or overflow.
        let end = entry.first_step.checked_add(entry.steps);
        if entry.steps == 0 || entry.steps > CHUNK_STEPS || end.is_none_or(|e| e > ix.pushed) {
            return Err(corrupt(
                &index_path,
                format!(
                    "{} claims steps {}+{}, outside the {} pushed (at most {CHUNK_STEPS} a file)",
                    entry.file, entry.first_step, entry.steps, ix.pushed
                ),
            ));
        }
        if entry.file.contains(['/', '\\']) || entry.file.starts_with('.') {
            return Err(corrupt(
                &index_path,
                format!("file name `{}` is not a plain name", entry.file),
            ));
        }
        if entry.first_step > next || entry.first_step + entry.steps < next {
            return Err(corrupt(
                &index_path,
                format!(
                    "{} covers steps {}..{}, but step {next} is the next one needed",
                    entry.file,
                    entry.first_step,
                    entry.first_step + entry.steps
                ),
            ));
        }
        let bytes = std::fs::read(&path).map_err(|source| ChunkError::Read {
            path: path.clone(),
            source,
        })?;
        if bytes.len() as u64 != entry.bytes || sha256_hex(&bytes) != entry.sha256 {
            return Err(corrupt(
                &path,
                format!(
                    "size or checksum differs from {} ({} bytes, expected {}): the file is damaged",
                    index_path.display(),
                    bytes.len(),
                    entry.bytes
                ),
            ));
        }
        buf.decode_steps(&bytes, entry)
            .map_err(|why| corrupt(&path, why))?;
        next = entry.first_step + entry.steps;
    }
    if next != ix.pushed {
        return Err(corrupt(
            &index_path,
            format!(
                "its files end at step {next}, but {} were pushed",
                ix.pushed
            ),
        ));
    }
    Ok((buf, ix))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::replay::Transition;

    fn cfg(capacity: usize) -> ReplayConfig {
        ReplayConfig {
            capacity,
            image_size: 2,
            num_objects: 2,
            obj_dim: 3,
            precision: Precision::F16,
            recency_fraction: 0.5,
            recency_base: 1.25,
            recency_mixture: Default::default(),
        }
    }

    fn push(buf: &mut ReplayBuffer, n: u64) {
        for _ in 0..n {
            let s = buf.total_pushed();
            let v = (s % 251) as u8;
            buf.push(Transition {
                frame: &[v; 12],
                objects: &[s as f32 * 0.5; 6],
                presence: &[s.is_multiple_of(2), true],
                action: (s % 7) as u32,
                reward: s as f32,
                terminated: s % 100 == 99,
                life_lost: s.is_multiple_of(13),
                first: s.is_multiple_of(100),
            })
            .unwrap();
        }
    }

    fn same(a: &ReplayBuffer, b: &ReplayBuffer) {
        assert_eq!(
            (a.len, a.pushed, a.episodes, a.oldest),
            (b.len, b.pushed, b.episodes, b.oldest)
        );
        let n = a.len;
        let starts: Vec<usize> = (0..n).collect();
        assert_eq!(a.gather(&starts, 1), b.gather(&starts, 1));
    }

    #[test]
    fn a_save_writes_only_new_chunks_and_the_tail_and_loads_back_the_same_buffer() {
        let dir = tempfile::tempdir().unwrap();
        let chunks = dir.path().join("replay");
        let mut store = ChunkStore::new(chunks.clone(), None);
        let mut buf = ReplayBuffer::new(cfg(5000));
        push(&mut buf, 300);
        let c1 = dir.path().join("c1");
        std::fs::create_dir_all(&c1).unwrap();
        let ix = store.save(&buf, &c1).unwrap();
        assert!(ix.chunks.is_empty(), "300 steps complete no chunk");
        assert_eq!(ix.tail.as_ref().unwrap().steps, 300);
        same(&buf, &load(&c1, &chunks, cfg(5000)).unwrap().0);

        push(&mut buf, 2000);
        let c2 = dir.path().join("c2");
        std::fs::create_dir_all(&c2).unwrap();
        let ix = store.save(&buf, &c2).unwrap();
        assert_eq!(ix.chunks.len(), 2);
        let modified = std::fs::metadata(chunks.join("chunk-00000000.bin"))
            .unwrap()
            .modified()
            .unwrap();
        push(&mut buf, 10);
        let c3 = dir.path().join("c3");
        std::fs::create_dir_all(&c3).unwrap();
        store.save(&buf, &c3).unwrap();
        // Complete chunks are written once.
        let again = std::fs::metadata(chunks.join("chunk-00000000.bin"))
            .unwrap()
            .modified()
            .unwrap();
        assert_eq!(modified, again);
        same(&buf, &load(&c3, &chunks, cfg(5000)).unwrap().0);
    }

    #[test]
    fn a_wrapped_ring_loads_exactly_and_drops_chunks_no_checkpoint_needs() {
        let dir = tempfile::tempdir().unwrap();
        let chunks = dir.path().join("replay");
        let mut store = ChunkStore::new(chunks.clone(), None);
        // Capacity not a multiple of the chunk size: the oldest chunk is partly evicted.
        let mut buf = ReplayBuffer::new(cfg(1500));
        let mut kept = Vec::new();
        for (i, n) in [700u64, 900, 1800, 400].into_iter().enumerate() {
            push(&mut buf, n);
            let c = dir.path().join(format!("c{i}"));
            std::fs::create_dir_all(&c).unwrap();
            kept.push(store.save(&buf, &c).unwrap());
            // Keep the newest two checkpoints, as training does.
            if kept.len() > 2 {
                kept.remove(0);
            }
            store.remove_unreferenced(&kept);
            let (loaded, _) = load(&c, &chunks, cfg(1500)).unwrap();
            same(&buf, &loaded);
        }
        assert_eq!(buf.total_pushed(), 3800);
        // The kept checkpoints hold steps 1900..3400 and 2300..3800: chunk 0 (0..1024) is
        // needed by neither, chunk 1 by the older one.
        assert!(!chunks.join("chunk-00000000.bin").exists());
        assert!(chunks.join("chunk-00000001.bin").exists());
        assert!(chunks.join("chunk-00000002.bin").exists());
        kept.remove(0);
        store.remove_unreferenced(&kept);
        assert!(!chunks.join("chunk-00000001.bin").exists());
    }

    #[test]
    fn a_damaged_or_missing_chunk_is_refused_by_name() {
        let dir = tempfile::tempdir().unwrap();
        let chunks = dir.path().join("replay");
        let mut store = ChunkStore::new(chunks.clone(), None);
        let mut buf = ReplayBuffer::new(cfg(5000));
        push(&mut buf, 2100);
        let c = dir.path().join("c");
        std::fs::create_dir_all(&c).unwrap();
        store.save(&buf, &c).unwrap();
        let p = chunks.join("chunk-00000001.bin");
        let mut bytes = std::fs::read(&p).unwrap();
        let mid = bytes.len() / 2;
        bytes[mid] ^= 1;
        std::fs::write(&p, &bytes).unwrap();
        let err = load(&c, &chunks, cfg(5000))
            .map(|_| ())
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("chunk-00000001.bin") && err.contains("damaged"),
            "{err}"
        );
        std::fs::remove_file(&p).unwrap();
        let err = load(&c, &chunks, cfg(5000))
            .map(|_| ())
            .unwrap_err()
            .to_string();
        assert!(err.contains("chunk-00000001.bin"), "{err}");
        // A tail that lost its last byte.
        let t = c.join(TAIL_FILE);
        let mut bytes = std::fs::read(&t).unwrap();
        bytes.pop();
        std::fs::write(&t, &bytes).unwrap();
        store.written.clear();
        store.save(&buf, &c).unwrap();
        assert!(
            load(&c, &chunks, cfg(5000)).is_ok(),
            "a full re-save repairs both"
        );
        let mut bytes = std::fs::read(&t).unwrap();
        bytes.pop();
        std::fs::write(&t, &bytes).unwrap();
        let err = load(&c, &chunks, cfg(5000))
            .map(|_| ())
            .unwrap_err()
            .to_string();
        assert!(err.contains(TAIL_FILE), "{err}");
    }
}
