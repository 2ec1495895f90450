//! Checkpoints in the run directory: `checkpoints/ckpt-<version>/` holding
//! `model.safetensors` (policy, value and ICM networks), `optimizer.safetensors`
//! (the three Adam states) and `state.json` (version, stage, beta, counters,
//! preset, grid size, the run config, and the size and CRC-32C of both files).
//!
//! A checkpoint is written into a temporary directory, synced, and renamed
//! into place, so a crash leaves either the old set or the new one; the last
//! K are kept. Loading verifies sizes, checksums, preset and shapes, and
//! refuses anything that does not match with an error naming the problem.

use std::collections::BTreeMap;
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use candle_core::Device;
use cmappo_common::Stage;
use cmappo_common::policy::PolicyKind;
use cmappo_common::preset::ModelPreset;
use cmappo_nn::nets::{GoalWeights, from_safetensors, to_safetensors};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::config::TrainConfig;
use crate::train::learner::{Counters, Learner};
use crate::train::teacher::Teacher;
use cmappo_common::crc32c::crc32c;

pub const FORMAT: u32 = 1;

#[derive(Debug, Error)]
pub enum CheckpointError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{0}: no checkpoint found (expected checkpoints/ckpt-*/state.json)")]
    NotFound(PathBuf),
    #[error("checkpoint {path}: {msg}")]
    Invalid { path: PathBuf, msg: String },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io {
        path: path.to_path_buf(),
        source,
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct FileSum {
    pub bytes: u64,
    pub crc32c: u32,
}

/// `state.json` of a checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CheckpointState {
    pub format: u32,
    pub version: u64,
    pub stage: u8,
    pub beta: f32,
    pub counters: Counters,
    pub model: ModelPreset,
    pub height: usize,
    pub width: usize,
    pub config: TrainConfig,
    pub files: BTreeMap<String, FileSum>,
    /// The policy's kind (DESIGN.md section 10), from its configuration;
    /// absent in checkpoints written before it was recorded, where
    /// [`CheckpointState::kind`] derives it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kind: Option<PolicyKind>,
}

impl CheckpointState {
    /// The recorded kind, or the one its configuration implies.
    pub fn kind(&self) -> PolicyKind {
        self.kind.unwrap_or_else(|| self.config.kind())
    }
}

pub fn checkpoints_dir(run_dir: &Path) -> PathBuf {
    run_dir.join("checkpoints")
}

fn write_synced(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    let mut f = fs::File::create(path).map_err(io(path))?;
    f.write_all(bytes).map_err(io(path))?;
    f.sync_all().map_err(io(path))
}

/// Writes a checkpoint of `learner` and prunes all but the newest `keep`.
pub fn save(run_dir: &Path, learner: &Learner) -> Result<PathBuf, CheckpointError> {
    let dir = checkpoints_dir(run_dir);
    fs::create_dir_all(&dir).map_err(io(&dir))?;
    let name = format!("ckpt-{:010}", learner.version);
    let tmp = dir.join(format!(".tmp-{name}-{}", std::process::id()));
    let _ = fs::remove_dir_all(&tmp);
    fs::create_dir_all(&tmp).map_err(io(&tmp))?;
    let invalid = |msg: String| CheckpointError::Invalid {
        path: tmp.clone(),
        msg,
    };
    let model = to_safetensors(&learner.nets.tensors("")).map_err(|e| invalid(e.to_string()))?;
    let mut opt = Vec::new();
    for (prefix, o) in [
        ("policy_opt.", &learner.policy_opt),
        ("value_opt.", &learner.value_opt),
        ("icm_opt.", &learner.icm_opt),
    ] {
        opt.extend(o.state(prefix).map_err(|e| invalid(e.to_string()))?);
    }
    let opt = to_safetensors(&opt).map_err(|e| invalid(e.to_string()))?;
    let mut files = BTreeMap::new();
    for (file, bytes) in [
        ("model.safetensors", &model),
        ("optimizer.safetensors", &opt),
    ] {
        write_synced(&tmp.join(file), bytes)?;
        files.insert(
            file.to_string(),
            FileSum {
                bytes: bytes.len() as u64,
                crc32c: crc32c(bytes),
            },
        );
    }
    let state = CheckpointState {
        format: FORMAT,
        version: learner.version,
        stage: learner.stage().get(),
        beta: learner.beta,
        counters: learner.counters.clone(),
        model: learner.cfg.model,
        height: learner.cfg.env.height,
        width: learner.cfg.env.width,
        config: learner.cfg.clone(),
        files,
        kind: Some(learner.cfg.kind()),
    };
    let json = serde_json::to_vec_pretty(&state).map_err(|e| invalid(e.to_string()))?;
    write_synced(&tmp.join("state.json"), &json)?;
    let dest = dir.join(&name);
    if dest.exists() {
        fs::remove_dir_all(&dest).map_err(io(&dest))?;
    }
    fs::rename(&tmp, &dest).map_err(io(&dest))?;
    if let Ok(d) = fs::File::open(&dir) {
        let _ = d.sync_all();
    }
    prune(&dir, learner.cfg.keep_checkpoints)?;
    Ok(dest)
}

/// Writes the policy of checkpoint (or run directory) `src` to `out` as a
/// small, self-describing model: `model.safetensors` with the `policy.*`
/// tensors only, `state.json` (the source's version, stage, counters and
/// config, the file's size and CRC-32C) and `config.json` (the run's config
/// alone, as `learner train --config` reads it). `learner eval --policy OUT` loads
/// it; it cannot be resumed (no value, ICM or optimizer state). `out` is
/// replaced atomically.
pub fn export(src: &Path, out: &Path) -> Result<PathBuf, CheckpointError> {
    let loaded = read(src)?;
    let invalid = |msg: String| CheckpointError::Invalid {
        path: loaded.path.clone(),
        msg,
    };
    let tensors = from_safetensors(&loaded.model, &Device::Cpu)
        .map_err(|e| invalid(format!("model.safetensors: {e}")))?;
    let mut policy: Vec<(String, candle_core::Tensor)> = tensors
        .into_iter()
        .filter(|(n, _)| n.starts_with("policy."))
        .collect();
    if policy.is_empty() {
        return Err(invalid(
            "model.safetensors holds no policy.* tensors".into(),
        ));
    }
    policy.sort_by(|a, b| a.0.cmp(&b.0));
    let model = to_safetensors(&policy).map_err(|e| invalid(e.to_string()))?;
    let parent = match out.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    fs::create_dir_all(&parent).map_err(io(&parent))?;
    let name = out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "model".into());
    let tmp = parent.join(format!(".tmp-{name}-{}", std::process::id()));
    let _ = fs::remove_dir_all(&tmp);
    fs::create_dir_all(&tmp).map_err(io(&tmp))?;
    write_synced(&tmp.join("model.safetensors"), &model)?;
    let mut state = loaded.state.clone();
    state.kind = Some(state.kind());
    state.files = BTreeMap::from([(
        "model.safetensors".to_string(),
        FileSum {
            bytes: model.len() as u64,
            crc32c: crc32c(&model),
        },
    )]);
    let json = serde_json::to_vec_pretty(&state).map_err(|e| invalid(e.to_string()))?;
    write_synced(&tmp.join("state.json"), &json)?;
    let cfg = serde_json::to_vec_pretty(&state.config).map_err(|e| invalid(e.to_string()))?;
    write_synced(&tmp.join("config.json"), &cfg)?;
    if out.exists() {
        fs::remove_dir_all(out).map_err(io(out))?;
    }
    fs::rename(&tmp, out).map_err(io(out))?;
    Ok(out.to_path_buf())
}

/// Complete checkpoints (with a state.json), oldest first.
pub fn list(run_dir: &Path) -> Result<Vec<PathBuf>, CheckpointError> {
    let dir = checkpoints_dir(run_dir);
    if !dir.exists() {
        return Ok(Vec::new());
    }
    let mut v: Vec<PathBuf> = fs::read_dir(&dir)
        .map_err(io(&dir))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("ckpt-"))
                && p.join("state.json").is_file()
        })
        .collect();
    v.sort();
    Ok(v)
}

fn prune(dir: &Path, keep: usize) -> Result<(), CheckpointError> {
    let run_dir = dir.parent().unwrap_or(dir);
    let all = list(run_dir)?;
    for old in all.iter().take(all.len().saturating_sub(keep)) {
        fs::remove_dir_all(old).map_err(io(old))?;
    }
    Ok(())
}

/// The newest complete checkpoint of a run directory.
pub fn latest(run_dir: &Path) -> Result<PathBuf, CheckpointError> {
    list(run_dir)?
        .pop()
        .ok_or_else(|| CheckpointError::NotFound(run_dir.to_path_buf()))
}

/// A checkpoint directory, or a run directory (its latest checkpoint).
pub fn resolve(path: &Path) -> Result<PathBuf, CheckpointError> {
    if path.join("state.json").is_file() {
        Ok(path.to_path_buf())
    } else {
        latest(path)
    }
}

/// The verified contents of a checkpoint.
#[derive(Debug)]
pub struct Loaded {
    pub path: PathBuf,
    pub state: CheckpointState,
    pub model: Vec<u8>,
    /// `None` for an exported policy ([`export`]), which can be evaluated
    /// but not resumed.
    pub optimizer: Option<Vec<u8>>,
}

/// Reads a checkpoint and checks its format and both files' sizes and CRCs.
pub fn read(path: &Path) -> Result<Loaded, CheckpointError> {
    let path = resolve(path)?;
    let invalid = |msg: String| CheckpointError::Invalid {
        path: path.clone(),
        msg,
    };
    let sp = path.join("state.json");
    let text = fs::read(&sp).map_err(io(&sp))?;
    // The format first, so that a checkpoint from another version of this
    // program is refused by its version, not by a field this one lacks.
    #[derive(Deserialize)]
    struct Format {
        format: u32,
    }
    let format = serde_json::from_slice::<Format>(&text)
        .map_err(|e| invalid(format!("state.json has no readable format version: {e}")))?
        .format;
    if format != FORMAT {
        return Err(invalid(format!(
            "format {format} is not the supported {FORMAT} (written by another version of cmappo)"
        )));
    }
    let state: CheckpointState = serde_json::from_slice(&text)
        .map_err(|e| invalid(format!("state.json is not a valid checkpoint state: {e}")))?;
    let read_checked = |file: &str| -> Result<Vec<u8>, CheckpointError> {
        let p = path.join(file);
        let bytes = fs::read(&p).map_err(io(&p))?;
        let sum = state
            .files
            .get(file)
            .ok_or_else(|| invalid(format!("state.json lists no {file}")))?;
        if bytes.len() as u64 != sum.bytes {
            return Err(invalid(format!(
                "{file} has {} bytes, state.json says {} (truncated?)",
                bytes.len(),
                sum.bytes
            )));
        }
        if crc32c(&bytes) != sum.crc32c {
            return Err(invalid(format!("{file} fails its CRC-32C check (corrupt)")));
        }
        Ok(bytes)
    };
    let model = read_checked("model.safetensors")?;
    let optimizer = if state.files.contains_key("optimizer.safetensors") {
        Some(read_checked("optimizer.safetensors")?)
    } else {
        None
    };
    Ok(Loaded {
        path,
        state,
        model,
        optimizer,
    })
}

/// A learner restored from a checkpoint, for a run whose config is `cfg`.
/// The checkpoint must have the same preset and grid size.
pub fn restore(path: &Path, cfg: TrainConfig) -> Result<Learner, CheckpointError> {
    let loaded = read(path)?;
    let invalid = |msg: String| CheckpointError::Invalid {
        path: loaded.path.clone(),
        msg,
    };
    let s = &loaded.state;
    let Some(opt_bytes) = loaded.optimizer.as_deref() else {
        return Err(invalid(
            "an exported policy (no optimizer state, policy weights only): it can be evaluated, not resumed".into(),
        ));
    };
    let mut learner = loaded_learner(&loaded, cfg, "", &["policy.", "value.", "icm."])?;
    let dev = Device::Cpu;
    let opt = from_safetensors(opt_bytes, &dev)
        .map_err(|e| invalid(format!("optimizer.safetensors: {e}")))?;
    for (prefix, o) in [
        ("policy_opt.", &mut learner.policy_opt),
        ("value_opt.", &mut learner.value_opt),
        ("icm_opt.", &mut learner.icm_opt),
    ] {
        o.load_state(prefix, &opt)
            .map_err(|e| invalid(format!("optimizer.safetensors: {e}")))?;
    }
    let stage = Stage::new(s.stage).map_err(|e| invalid(e.to_string()))?;
    learner.version = s.version;
    learner.beta = s.beta;
    learner.counters = s.counters.clone();
    learner.teacher = Teacher::new(learner.cfg.curriculum.clone(), stage);
    Ok(learner)
}

/// A new learner for `cfg` whose weights start as those of the checkpoint,
/// run directory or exported policy at `path` (`init_from`): the same
/// preset and grid size, every tensor the file holds checked and loaded
/// (the policy's required), the rest (an exported policy's critic and
/// ICM) as [`Learner::new`] made them; optimizer, counters, beta and stage
/// are a new run's.
pub fn warm_start(path: &Path, cfg: TrainConfig) -> Result<Learner, CheckpointError> {
    let loaded = read(path)?;
    loaded_learner(
        &loaded,
        cfg,
        "a warm start needs the same preset and grid: ",
        &["policy."],
    )
}

/// The frozen network of the `start` imitation teacher: the goal policy at
/// `path` (the run's `init_from`) as a warm start of `cfg` would load it
/// (grown layers at zero), on the plain weights an actor runs.
pub fn start_policy(path: &Path, cfg: &TrainConfig) -> Result<GoalWeights, CheckpointError> {
    let learner = warm_start(path, cfg.clone())?;
    let invalid = |msg: String| CheckpointError::Invalid {
        path: path.to_path_buf(),
        msg,
    };
    let net = learner.nets.policy.goal().ok_or_else(|| {
        invalid(format!(
            "the start teacher imitates a goal policy; the {} preset has none",
            cfg.model
        ))
    })?;
    GoalWeights::of(net).map_err(|e| invalid(format!("the start teacher's network: {e}")))
}

/// Whether a warm start may take the weights of a `from` policy into a
/// `to` network that differs from it by layers that start at zero: a
/// `goals-alone` policy into `goals-patch`, whose patch layers
/// (`*.cand_patch.*`) keep their zero start, so the warm-started network
/// scores as the loaded one did.
fn grows_into(from: ModelPreset, to: ModelPreset) -> bool {
    from == ModelPreset::GoalsAlone && to == ModelPreset::GoalsPatch
}

/// The variables a warm start by [`grows_into`] leaves at their start.
fn grown(name: &str) -> bool {
    cmappo_nn::goalnet::is_patch_var(name)
}

/// A new learner for `cfg` with the weights of `loaded` (which must have
/// the same preset and grid size; the message starts with `why`), every
/// tensor it holds checked and set, those under `required` present.
fn loaded_learner(
    loaded: &Loaded,
    cfg: TrainConfig,
    why: &str,
    required: &[&str],
) -> Result<Learner, CheckpointError> {
    let invalid = |msg: String| CheckpointError::Invalid {
        path: loaded.path.clone(),
        msg,
    };
    let s = &loaded.state;
    // Only a warm start (which requires the policy alone) may grow a model.
    let grows = required == ["policy."] && grows_into(s.model, cfg.model);
    if (s.model != cfg.model && !grows) || s.height != cfg.env.height || s.width != cfg.env.width {
        return Err(invalid(format!(
            "{why}trained with the {} preset on {}x{}, this run uses {} on {}x{}",
            s.model, s.height, s.width, cfg.model, cfg.env.height, cfg.env.width
        )));
    }
    let learner = Learner::new(cfg).map_err(|e| invalid(e.to_string()))?;
    let model = from_safetensors(&loaded.model, &Device::Cpu)
        .map_err(|e| invalid(format!("model.safetensors: {e}")))?;
    let required = if grows {
        // Every policy tensor but the grown layers must be in the file.
        if let Some((name, _)) = learner
            .nets
            .vars("policy.")
            .into_iter()
            .find(|(n, _)| !grown(n) && !model.contains_key(n))
        {
            return Err(invalid(format!(
                "model.safetensors: tensor {name:?} is missing"
            )));
        }
        &[][..]
    } else {
        required
    };
    learner
        .nets
        .load(&model, required)
        .map_err(|e| invalid(format!("model.safetensors: {e}")))?;
    Ok(learner)
}

#[cfg(test)]
mod tests {
    use super::*;
    use cmappo_actor::rollout::{RolloutConfig, RolloutWorker};

    /// A smoke-config learner after one real update.
    pub(crate) fn trained_learner(cfg: &TrainConfig) -> Learner {
        let mut l = Learner::new(cfg.clone()).unwrap();
        let rc = RolloutConfig {
            preset: cfg.model,
            env: cfg.env.clone(),
            agents_min: cfg.agents_min,
            agents_max: cfg.agents_max,
            maps: cfg.maps.clone(),
            envs: 4,
            segment_steps: cfg.segment_steps,
            seed: 1,
            goals: cfg.goals,
            true_map: cfg.ppo.reads_true_map(),
        };
        let mut w = RolloutWorker::new(rc, &l.nets.policy_bytes().unwrap(), 0, l.stage()).unwrap();
        let (mut segs, mut ended) = (Vec::new(), Vec::new());
        while !l.ready() {
            w.step(&mut segs, &mut ended).unwrap();
            for s in segs.drain(..) {
                assert!(matches!(
                    l.ingest(s),
                    crate::train::learner::Ingest::Accepted
                ));
            }
        }
        l.update().unwrap().unwrap();
        l
    }

    fn small() -> TrainConfig {
        let mut c = TrainConfig::smoke();
        c.ppo.batch = 256;
        c.ppo.minibatch = 128;
        c.keep_checkpoints = 2;
        c
    }

    fn scratch(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("cmappo-ckpt-{name}-{}", std::process::id()));
        let _ = fs::remove_dir_all(&d);
        d
    }

    /// A model directory from another format version (with a field this
    /// version does not know) is refused by its version; the shipped models
    /// load with the kind they record.
    #[test]
    fn other_format_versions_are_refused_by_their_version() {
        let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/table1-ego");
        let l = read(&shipped).unwrap();
        assert_eq!(l.state.kind(), PolicyKind::Learned);
        let dir = scratch("format");
        fs::create_dir_all(&dir).unwrap();
        for f in ["model.safetensors", "state.json"] {
            fs::copy(shipped.join(f), dir.join(f)).unwrap();
        }
        let text = fs::read_to_string(dir.join("state.json")).unwrap();
        let newer = text.replacen(
            "\"format\": 1,",
            "\"format\": 2,\n  \"added_later\": true,",
            1,
        );
        assert_ne!(newer, text);
        fs::write(dir.join("state.json"), newer).unwrap();
        let e = read(&dir).unwrap_err().to_string();
        assert!(e.contains("format 2 is not the supported 1"), "{e}");
    }

    #[test]
    fn save_restore_is_identical_and_old_ones_are_pruned() {
        let cfg = small();
        let mut l = trained_learner(&cfg);
        l.beta = 0.125;
        l.counters.episodes = 42;
        let dir = scratch("identical");
        for _ in 0..3 {
            save(&dir, &l).unwrap();
            l.version += 1;
        }
        l.version -= 1;
        let kept = list(&dir).unwrap();
        assert_eq!(kept.len(), 2, "{kept:?}");
        assert!(
            kept.last()
                .unwrap()
                .ends_with(format!("ckpt-{:010}", l.version))
        );
        let r = restore(&dir.join(kept.last().unwrap()), cfg.clone()).unwrap();
        assert_eq!(
            (r.version, r.beta, r.stage()),
            (l.version, l.beta, l.stage())
        );
        assert_eq!(r.counters, l.counters);
        for ((na, a), (nb, b)) in l.nets.tensors("").iter().zip(r.nets.tensors("")) {
            assert_eq!(na, &nb);
            assert_eq!(
                a.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                b.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                "{na}"
            );
        }
        let (sa, sb) = (
            l.policy_opt.state("p.").unwrap(),
            r.policy_opt.state("p.").unwrap(),
        );
        for ((na, a), (_, b)) in sa.iter().zip(&sb) {
            assert_eq!(
                a.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                b.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                "{na}"
            );
        }
        assert_eq!(r.policy_opt.steps(), l.policy_opt.steps());
        // A run directory resolves to its newest checkpoint.
        assert_eq!(resolve(&dir).unwrap(), *kept.last().unwrap());
        let _ = fs::remove_dir_all(&dir);
    }

    /// A `goals-alone` policy (a checkpoint of the preset's network, as the
    /// model shipped before the patches was) warm-starts `goals-patch`:
    /// every tensor it holds is taken, the patch layers stay at zero; the
    /// other way round, and a resume across the two, are refused.
    #[test]
    fn a_goals_alone_policy_grows_into_goals_patch() {
        let alone = TrainConfig::table1_goals();
        let src = scratch("grow-src");
        let shipped = save(&src, &Learner::new(alone.clone()).unwrap()).unwrap();
        let mut cfg = alone.clone();
        cfg.model = ModelPreset::GoalsPatch;
        cfg.goals.patch = 4;
        cfg.validate().unwrap();
        let w = warm_start(&shipped, cfg.clone()).unwrap();
        let file = from_safetensors(&read(&shipped).unwrap().model, &Device::Cpu).unwrap();
        let mut grown_seen = 0;
        for (name, t) in w.nets.tensors("policy.") {
            let v = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            if grown(&name) {
                assert!(v.iter().all(|&x| x == 0.0), "{name}");
                grown_seen += 1;
            } else {
                let f = file[&name].flatten_all().unwrap().to_vec1::<f32>().unwrap();
                assert_eq!(v, f, "{name}");
            }
        }
        assert_eq!(grown_seen, 2, "team and alone networks");
        let dir = scratch("grow");
        save(&dir, &w).unwrap();
        let err = warm_start(&dir, alone).unwrap_err().to_string();
        assert!(err.contains("same preset"), "{err}");
        let mut resumed = cfg;
        resumed.model = ModelPreset::GoalsAlone;
        resumed.goals.patch = 0;
        let err = restore(&dir, resumed).unwrap_err().to_string();
        assert!(err.contains("goals-patch"), "{err}");
        let _ = fs::remove_dir_all(&dir);
        let _ = fs::remove_dir_all(&src);
    }

    #[test]
    fn an_exported_policy_loads_for_evaluation_and_refuses_to_resume() {
        let cfg = small();
        let l = trained_learner(&cfg);
        let dir = scratch("export");
        save(&dir, &l).unwrap();
        let out = dir.join("models").join("smoke");
        export(&dir, &out).unwrap();
        // Exporting again replaces it in place.
        export(&dir, &out).unwrap();
        let e = read(&out).unwrap();
        assert!(e.optimizer.is_none());
        let text = fs::read_to_string(out.join("config.json")).unwrap();
        assert_eq!(TrainConfig::from_json("config.json", &text).unwrap(), cfg);
        assert_eq!(e.state.version, l.version);
        assert_eq!(e.model, l.nets.policy_bytes().unwrap());
        let m = cmappo_nn::nets::PolicyModel::new(
            cfg.model,
            cfg.env.height,
            cfg.env.width,
            &Device::Cpu,
        )
        .unwrap();
        m.load_bytes(&e.model).unwrap();
        let err = restore(&out, cfg.clone()).unwrap_err().to_string();
        assert!(err.contains("exported policy"), "{err}");
        // A warm start from it: the policy's weights, a new run's counters.
        let w = warm_start(&out, cfg.clone()).unwrap();
        assert_eq!(
            w.nets.policy_bytes().unwrap(),
            l.nets.policy_bytes().unwrap()
        );
        assert_eq!((w.version, w.counters.samples_trained), (0, 0));
        // From the run directory it takes the critic too.
        let full = warm_start(&dir, cfg.clone()).unwrap();
        for ((na, a), (_, b)) in l
            .nets
            .tensors("value.")
            .iter()
            .zip(full.nets.tensors("value."))
        {
            assert_eq!(
                a.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                b.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                "{na}"
            );
        }
        let mut other = cfg.clone();
        other.env.height += 2;
        let err = warm_start(&out, other).unwrap_err().to_string();
        assert!(
            err.contains("a warm start needs the same preset and grid"),
            "{err}"
        );
        // The export is checked like a checkpoint.
        let f = out.join("model.safetensors");
        let mut bad = fs::read(&f).unwrap();
        let i = bad.len() - 5;
        bad[i] ^= 1;
        fs::write(&f, &bad).unwrap();
        assert!(read(&out).unwrap_err().to_string().contains("CRC-32C"));
        let _ = fs::remove_dir_all(&dir);
    }

    #[test]
    fn corrupt_truncated_and_mismatched_checkpoints_are_refused() {
        let cfg = small();
        let l = trained_learner(&cfg);
        let dir = scratch("corrupt");
        let ck = save(&dir, &l).unwrap();
        let model = ck.join("model.safetensors");
        let good = fs::read(&model).unwrap();
        // Truncated.
        fs::write(&model, &good[..good.len() / 2]).unwrap();
        let e = read(&ck).unwrap_err().to_string();
        assert!(e.contains("truncated"), "{e}");
        // One flipped byte.
        let mut bad = good.clone();
        let i = bad.len() - 10;
        bad[i] ^= 0xff;
        fs::write(&model, &bad).unwrap();
        let e = read(&ck).unwrap_err().to_string();
        assert!(e.contains("CRC-32C"), "{e}");
        fs::write(&model, &good).unwrap();
        // Another preset or grid size.
        let mut other = cfg.clone();
        other.model = ModelPreset::Paper;
        let e = restore(&ck, other).unwrap_err().to_string();
        assert!(e.contains("paper") && e.contains("grid"), "{e}");
        let mut other = cfg.clone();
        other.env.height = 12;
        assert!(restore(&ck, other).unwrap_err().to_string().contains("8x8"));
        // A garbage state.json.
        fs::write(ck.join("state.json"), b"{not json").unwrap();
        assert!(read(&ck).unwrap_err().to_string().contains("state.json"));
        // Nothing there at all.
        let e = latest(&scratch("empty")).unwrap_err().to_string();
        assert!(e.contains("no checkpoint"), "{e}");
        let _ = fs::remove_dir_all(&dir);
    }
}
