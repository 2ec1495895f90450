//! `cmappo._core`: the Rust side of the Python package (PyO3).
//!
//! Three classes, wrapped in Python by `python/cmappo/` (the PettingZoo and
//! Gymnasium interfaces live there):
//! - [`Team`]: one episode of the simulator, stepped one team step per call.
//! - [`VecEnv`]: many teams stepped in one call with the GIL released,
//!   writing into arrays the caller allocated once (next-step autoreset).
//! - [`Policy`]: a built-in planner or a trained policy from a checkpoint
//!   or model directory, acting on a [`Team`].
//!
//! Every argument that comes from Python is checked here and a bad one is
//! a `ValueError` naming it; nothing panics across the boundary.

use std::path::Path;
use std::sync::{Arc, Mutex};

use cmappo_common::episode::policy_seed;
use cmappo_common::frontier::{Baseline, PlannerParams};
use cmappo_common::metrics::EpisodeMetrics;
use cmappo_common::obs::{CHANNELS, Plane};
use cmappo_common::policy::{PolicyKind, TeamPolicy};
use cmappo_common::{Action, CommonError, Env, EnvConfig, MapKind, RewardConfig, Stage};
use cmappo_learner::checkpoint;
use cmappo_learner::policy::{ActionMode, PolicySource};
use cmappo_learner::render::{Painter, to_rgb};
use cmappo_nn::nets::NetPolicy;
use numpy::ndarray::{Array2, Array3, Array4};
use numpy::{
    IntoPyArray, PyArray1, PyArray2, PyArray3, PyArrayDyn, PyArrayMethods, PyReadonlyArray2,
    PyUntypedArrayMethods,
};
use pyo3::exceptions::{PyOSError, PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;

fn value_error(e: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(e.to_string())
}

/// The error of a bad environment setting, naming the argument.
fn config_error(e: CommonError) -> PyErr {
    let arg = match &e {
        CommonError::GridSize { .. } => "height/width",
        CommonError::AgentCount { .. } => "agents",
        CommonError::TooFewFreeCells { .. } => "agents (the grid is too small for the team)",
        CommonError::ScanRange(_) => "scan_range",
        CommonError::MaxSteps => "max_steps",
        CommonError::Stage(_) => "stage",
        CommonError::MapKind(_) => "map_kind",
        _ => "environment",
    };
    PyValueError::new_err(format!("{arg}: {e}"))
}

/// The environment settings from the Python arguments, checked, with the
/// first map generated to catch a grid too small for the team.
fn env_config(
    map_kind: &str,
    agents: usize,
    height: usize,
    width: usize,
    stage: u8,
    scan_range: usize,
    max_steps: u32,
) -> PyResult<EnvConfig> {
    let cfg = EnvConfig {
        height,
        width,
        map_kind: map_kind.parse::<MapKind>().map_err(config_error)?,
        agents,
        scan_range,
        max_steps,
        stage: Stage::new(stage).map_err(config_error)?,
        rewards: RewardConfig::default(),
    };
    cfg.validate().map_err(config_error)?;
    Env::new(cfg.clone(), 0).map_err(config_error)?;
    Ok(cfg)
}

fn map_kind_name(k: MapKind) -> &'static str {
    match k {
        MapKind::Maze => "maze",
        MapKind::Office => "office",
    }
}

/// Actions from Python ids, checked.
fn actions_from(ids: &[u8], agents: usize, out: &mut Vec<Action>) -> PyResult<()> {
    if ids.len() != agents {
        return Err(PyValueError::new_err(format!(
            "actions: expected {agents} actions (one per agent), got {}",
            ids.len()
        )));
    }
    out.clear();
    for &a in ids {
        out.push(Action::try_from(a).map_err(|e| PyValueError::new_err(format!("actions: {e}")))?);
    }
    Ok(())
}

/// The team map (H, W) and the agents' (row, col).
type CompactView<'py> = (Bound<'py, PyArray2<u8>>, Vec<(u16, u16)>);

/// One episode of the simulator: the rules, rewards and maps of
/// `learner eval` (the episode of seed S is eval's episode of seed S).
#[pyclass(module = "cmappo._core")]
#[derive(Debug)]
pub struct Team {
    cfg: EnvConfig,
    env: Env,
    seed: u64,
    painter: Option<Painter>,
    actions: Vec<Action>,
}

impl Team {
    fn metrics_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let m = EpisodeMetrics::of(&self.env);
        let d = PyDict::new(py);
        d.set_item("team_steps", m.team_steps)?;
        d.set_item("success", m.success)?;
        d.set_item("amd", m.amd)?;
        d.set_item("steps_to_90", m.steps_to_90)?;
        d.set_item("steps_to_100", m.steps_to_100)?;
        d.set_item("overlap", m.overlap)?;
        d.set_item("lower_bound_amd", m.lower_bound_amd)?;
        d.set_item("lower_bound_steps", m.lower_bound_steps)?;
        d.set_item("blocked_moves", m.blocked_moves)?;
        d.set_item("longest_still", m.longest_still)?;
        d.set_item("coverage", self.env.coverage())?;
        Ok(d)
    }
}

#[pymethods]
impl Team {
    #[new]
    #[pyo3(signature = (map_kind = "maze", agents = 4, height = 20, width = 20, stage = 4, scan_range = 1, max_steps = 1000, seed = 0))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        map_kind: &str,
        agents: usize,
        height: usize,
        width: usize,
        stage: u8,
        scan_range: usize,
        max_steps: u32,
        seed: u64,
    ) -> PyResult<Self> {
        let cfg = env_config(
            map_kind, agents, height, width, stage, scan_range, max_steps,
        )?;
        let env = Env::new(cfg.clone(), seed).map_err(config_error)?;
        Ok(Self {
            cfg,
            env,
            seed,
            painter: None,
            actions: Vec::with_capacity(agents),
        })
    }

    /// Starts the episode of `seed` (the map, region and starts of
    /// `learner eval`'s episode with that seed).
    fn reset(&mut self, seed: u64) -> PyResult<()> {
        self.env = Env::new(self.cfg.clone(), seed).map_err(config_error)?;
        self.seed = seed;
        if let Some(p) = &mut self.painter {
            *p = Painter::new(&self.env, p.cell(), &self.cfg.map_kind.to_string())
                .map_err(value_error)?;
        }
        Ok(())
    }

    /// One team step: `actions` holds one id per agent (0 up, 1 down,
    /// 2 left, 3 right). Returns (rewards per agent, terminated, truncated).
    fn step(&mut self, actions: Vec<u8>) -> PyResult<(Vec<f32>, bool, bool)> {
        actions_from(&actions, self.env.agents(), &mut self.actions)?;
        let info = self
            .env
            .step(&self.actions)
            .map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
        if let Some(p) = &mut self.painter {
            p.note_positions(&self.env);
        }
        Ok((self.env.rewards().to_vec(), info.terminated, info.truncated))
    }

    /// The five 0/1 planes of every agent, (agents, 5, H, W), as uint8
    /// (`dtype="uint8"`) or float32 (`dtype="float32"`).
    #[pyo3(signature = (dtype = "uint8"))]
    fn observation<'py>(&self, py: Python<'py>, dtype: &str) -> PyResult<Bound<'py, PyAny>> {
        let (k, h, w) = (self.env.agents(), self.env.height(), self.env.width());
        let obs = self.env.observation();
        match dtype {
            "uint8" => {
                let mut v = vec![0u8; k * CHANNELS * h * w];
                obs.encode_team(&mut v);
                let a = Array4::from_shape_vec((k, CHANNELS, h, w), v).map_err(value_error)?;
                Ok(a.into_pyarray(py).into_any())
            }
            "float32" => {
                let mut v = vec![0f32; k * CHANNELS * h * w];
                obs.encode_team(&mut v);
                let a = Array4::from_shape_vec((k, CHANNELS, h, w), v).map_err(value_error)?;
                Ok(a.into_pyarray(py).into_any())
            }
            other => Err(PyValueError::new_err(format!(
                "dtype: {other:?} is not one of 'uint8', 'float32'"
            ))),
        }
    }

    /// The compact form (what crosses the wire): the team map, one byte per
    /// cell (0 unknown, 1 free, 2 wall), (H, W) uint8, and each agent's
    /// (row, col).
    fn compact<'py>(&self, py: Python<'py>) -> PyResult<CompactView<'py>> {
        let (h, w) = (self.env.height(), self.env.width());
        let map =
            Array2::from_shape_vec((h, w), self.env.team_map().to_vec()).map_err(value_error)?;
        let pos = self
            .env
            .positions()
            .iter()
            .map(|p| (p.row, p.col))
            .collect();
        Ok((map.into_pyarray(py), pos))
    }

    /// The episode's metrics so far (`learner eval`'s per-episode fields:
    /// `amd` is `max_steps` until the team finishes) and the coverage.
    fn metrics<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        self.metrics_dict(py)
    }

    /// The picture `learner render` draws of the current state, (h, w, 3)
    /// uint8 RGB, `cell` pixels per grid cell.
    #[pyo3(signature = (cell = 16))]
    fn render<'py>(&mut self, py: Python<'py>, cell: usize) -> PyResult<Bound<'py, PyArray3<u8>>> {
        if cell == 0 || cell > 64 {
            return Err(PyValueError::new_err(format!(
                "cell: {cell} pixels per cell is outside 1 to 64"
            )));
        }
        let label = self.cfg.map_kind.to_string();
        let painter = match &mut self.painter {
            Some(p) if p.cell() == cell => p,
            slot => slot.insert(Painter::new(&self.env, cell, &label).map_err(value_error)?),
        };
        let frame = painter.frame(&self.env);
        let (h, w) = (painter.height, painter.width);
        let rgb = Array3::from_shape_vec((h, w, 3), to_rgb(&frame)).map_err(value_error)?;
        Ok(rgb.into_pyarray(py))
    }

    /// The team map as text (`#` wall, `.` free, `?` unknown, digits agents).
    fn ascii(&self) -> String {
        self.env.team_ascii()
    }

    #[getter]
    fn seed(&self) -> u64 {
        self.seed
    }
    #[getter]
    fn agents(&self) -> usize {
        self.env.agents()
    }
    #[getter]
    fn height(&self) -> usize {
        self.env.height()
    }
    #[getter]
    fn width(&self) -> usize {
        self.env.width()
    }
    #[getter]
    fn map_kind(&self) -> &'static str {
        map_kind_name(self.cfg.map_kind)
    }
    #[getter]
    fn stage(&self) -> u8 {
        self.cfg.stage.get()
    }
    #[getter]
    fn scan_range(&self) -> usize {
        self.cfg.scan_range
    }
    #[getter]
    fn max_steps(&self) -> u32 {
        self.cfg.max_steps
    }
    /// Team steps taken in this episode.
    #[getter]
    fn steps(&self) -> u32 {
        self.env.steps()
    }
    /// Cells each agent actually moved.
    #[getter]
    fn moves(&self) -> Vec<u32> {
        self.env.moves().to_vec()
    }
    /// Share of the target cells the team knows.
    #[getter]
    fn coverage(&self) -> f64 {
        self.env.coverage()
    }
    #[getter]
    fn done(&self) -> bool {
        self.env.is_done()
    }
    /// Every target cell is known.
    #[getter]
    fn terminated(&self) -> bool {
        self.env.is_terminated()
    }
    /// The step limit came first.
    #[getter]
    fn truncated(&self) -> bool {
        self.env.is_done() && !self.env.is_terminated()
    }
    #[getter]
    fn positions(&self) -> Vec<(u16, u16)> {
        self.env
            .positions()
            .iter()
            .map(|p| (p.row, p.col))
            .collect()
    }
}

/// Many teams of one configuration stepped in one call, with the GIL
/// released, writing into arrays the caller allocated once. Autoreset is
/// next-step (Gymnasium's default): a team whose episode ended on the
/// previous call ignores its actions, starts its next episode (the next
/// seed of the sequence) and reports reward 0, not terminated, not
/// truncated.
#[pyclass(module = "cmappo._core")]
#[derive(Debug)]
pub struct VecEnv {
    cfg: EnvConfig,
    envs: Vec<Env>,
    seeds: Vec<u64>,
    needs_reset: Vec<bool>,
    next_seed: u64,
    actions: Vec<Action>,
}

/// Mutable views of the step's output arrays other than the observations.
struct StepOut<'a> {
    rewards: &'a mut [f32],
    terminated: &'a mut [bool],
    truncated: &'a mut [bool],
    stats: &'a mut [f64],
}

/// The caller's output arrays of one call, as Python gave them.
struct Arrays<'a, 'py> {
    obs: &'a Bound<'py, PyAny>,
    rewards: &'a Bound<'py, PyArray2<f32>>,
    terminated: &'a Bound<'py, PyArray1<bool>>,
    truncated: &'a Bound<'py, PyArray1<bool>>,
    stats: &'a Bound<'py, PyArray2<f64>>,
}

/// Per-team values of the `stats` array at an episode's end: AMD, success,
/// coverage, team steps; NaN on every other step.
const STATS: usize = 4;

impl VecEnv {
    fn check_shapes(&self, obs_shape: &[usize], per: usize) -> PyResult<()> {
        let n = self.envs.len();
        let want = [
            n,
            self.cfg.agents,
            CHANNELS,
            self.cfg.height,
            self.cfg.width,
        ];
        if obs_shape != want || obs_shape.iter().product::<usize>() != n * per {
            return Err(PyValueError::new_err(format!(
                "obs: shape {obs_shape:?}, expected {want:?}"
            )));
        }
        Ok(())
    }

    fn run<T: Plane>(
        &mut self,
        actions: Option<&[u8]>,
        obs: &mut [T],
        out: StepOut<'_>,
    ) -> Result<(), String> {
        let k = self.cfg.agents;
        let per = k * CHANNELS * self.cfg.height * self.cfg.width;
        for i in 0..self.envs.len() {
            let o = &mut obs[i * per..(i + 1) * per];
            let r = &mut out.rewards[i * k..(i + 1) * k];
            let st = &mut out.stats[i * STATS..(i + 1) * STATS];
            st.fill(f64::NAN);
            out.terminated[i] = false;
            out.truncated[i] = false;
            match actions {
                Some(ids) if !self.needs_reset[i] => {
                    self.actions.clear();
                    for &a in &ids[i * k..(i + 1) * k] {
                        self.actions
                            .push(Action::try_from(a).map_err(|e| e.to_string())?);
                    }
                    let env = &mut self.envs[i];
                    let info = env.step(&self.actions).map_err(|e| e.to_string())?;
                    r.copy_from_slice(env.rewards());
                    out.terminated[i] = info.terminated;
                    out.truncated[i] = info.truncated;
                    if info.done() {
                        let m = EpisodeMetrics::of(env);
                        st.copy_from_slice(&[
                            m.amd,
                            m.success as u8 as f64,
                            env.coverage(),
                            m.team_steps as f64,
                        ]);
                        self.needs_reset[i] = true;
                    }
                }
                _ => {
                    if actions.is_some() {
                        let seed = self.next_seed;
                        self.next_seed = self.next_seed.wrapping_add(1);
                        self.envs[i] =
                            Env::new(self.cfg.clone(), seed).map_err(|e| e.to_string())?;
                        self.seeds[i] = seed;
                    }
                    self.needs_reset[i] = false;
                    r.fill(0.0);
                }
            }
            self.envs[i].observation().encode_team(o);
        }
        Ok(())
    }

    fn call(
        &mut self,
        py: Python<'_>,
        actions: Option<&[u8]>,
        arrays: Arrays<'_, '_>,
    ) -> PyResult<()> {
        let Arrays {
            obs,
            rewards,
            terminated,
            truncated,
            stats,
        } = arrays;
        let n = self.envs.len();
        let k = self.cfg.agents;
        let per = k * CHANNELS * self.cfg.height * self.cfg.width;
        if rewards.shape() != [n, k] {
            return Err(PyValueError::new_err(format!(
                "rewards: shape {:?}, expected {:?}",
                rewards.shape(),
                [n, k]
            )));
        }
        for (name, a) in [("terminated", terminated), ("truncated", truncated)] {
            if a.shape() != [n] {
                return Err(PyValueError::new_err(format!(
                    "{name}: shape {:?}, expected [{n}]",
                    a.shape()
                )));
            }
        }
        if stats.shape() != [n, STATS] {
            return Err(PyValueError::new_err(format!(
                "stats: shape {:?}, expected [{n}, {STATS}]",
                stats.shape()
            )));
        }
        let mut rw = rewards.readwrite();
        let mut te = terminated.readwrite();
        let mut tr = truncated.readwrite();
        let mut sw = stats.readwrite();
        let contiguous = |what: &str| PyValueError::new_err(format!("{what}: not C-contiguous"));
        let rewards = rw.as_slice_mut().map_err(|_| contiguous("rewards"))?;
        let terminated = te.as_slice_mut().map_err(|_| contiguous("terminated"))?;
        let truncated = tr.as_slice_mut().map_err(|_| contiguous("truncated"))?;
        let stats = sw.as_slice_mut().map_err(|_| contiguous("stats"))?;
        let rest = StepOut {
            rewards,
            terminated,
            truncated,
            stats,
        };
        if let Ok(o) = obs.cast::<PyArrayDyn<u8>>() {
            self.run_into(py, actions, o, per, rest)
        } else if let Ok(o) = obs.cast::<PyArrayDyn<f32>>() {
            self.run_into(py, actions, o, per, rest)
        } else {
            Err(PyValueError::new_err(
                "obs: expected a uint8 or float32 numpy array",
            ))
        }
    }

    /// [`Self::run`] with the GIL released, writing the observations into
    /// `obs` and the rest into `rest`'s slices.
    fn run_into<T: Plane + numpy::Element>(
        &mut self,
        py: Python<'_>,
        actions: Option<&[u8]>,
        obs: &Bound<'_, PyArrayDyn<T>>,
        per: usize,
        rest: StepOut<'_>,
    ) -> PyResult<()> {
        self.check_shapes(obs.shape(), per)?;
        let mut ow = obs.readwrite();
        let obs = ow
            .as_slice_mut()
            .map_err(|_| PyValueError::new_err("obs: not C-contiguous"))?;
        py.detach(|| self.run(actions, obs, rest))
            .map_err(PyValueError::new_err)
    }
}

#[pymethods]
impl VecEnv {
    #[new]
    #[pyo3(signature = (num_envs, map_kind = "maze", agents = 4, height = 20, width = 20, stage = 4, scan_range = 1, max_steps = 1000, seed = 0))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        num_envs: usize,
        map_kind: &str,
        agents: usize,
        height: usize,
        width: usize,
        stage: u8,
        scan_range: usize,
        max_steps: u32,
        seed: u64,
    ) -> PyResult<Self> {
        if num_envs == 0 {
            return Err(PyValueError::new_err("num_envs: at least 1 team is needed"));
        }
        let cfg = env_config(
            map_kind, agents, height, width, stage, scan_range, max_steps,
        )?;
        let mut v = Self {
            envs: Vec::with_capacity(num_envs),
            seeds: Vec::with_capacity(num_envs),
            needs_reset: vec![false; num_envs],
            next_seed: 0,
            actions: Vec::with_capacity(agents),
            cfg,
        };
        v.start(seed)?;
        Ok(v)
    }

    #[getter]
    fn num_envs(&self) -> usize {
        self.envs.len()
    }
    #[getter]
    fn agents(&self) -> usize {
        self.cfg.agents
    }
    #[getter]
    fn height(&self) -> usize {
        self.cfg.height
    }
    #[getter]
    fn width(&self) -> usize {
        self.cfg.width
    }
    #[getter]
    fn max_steps(&self) -> u32 {
        self.cfg.max_steps
    }
    /// The seed of every team's current episode.
    #[getter]
    fn seeds(&self) -> Vec<u64> {
        self.seeds.clone()
    }

    /// Team i starts the episode of `seed + i`; later episodes take
    /// `seed + num_envs`, `seed + num_envs + 1`, ... in the order the teams
    /// finish (team order within a call).
    fn start(&mut self, seed: u64) -> PyResult<()> {
        let n = self.needs_reset.len();
        self.envs.clear();
        self.seeds.clear();
        for i in 0..n as u64 {
            let s = seed.wrapping_add(i);
            self.envs
                .push(Env::new(self.cfg.clone(), s).map_err(config_error)?);
            self.seeds.push(s);
        }
        self.needs_reset.fill(false);
        self.next_seed = seed.wrapping_add(n as u64);
        Ok(())
    }

    /// Writes every team's current observation into `obs`
    /// ((num_envs, agents, 5, H, W), uint8 or float32, C-contiguous) and
    /// zeros into `rewards`, `terminated`, `truncated`, NaN into `stats`.
    fn observe(
        &mut self,
        py: Python<'_>,
        obs: &Bound<'_, PyAny>,
        rewards: &Bound<'_, PyArray2<f32>>,
        terminated: &Bound<'_, PyArray1<bool>>,
        truncated: &Bound<'_, PyArray1<bool>>,
        stats: &Bound<'_, PyArray2<f64>>,
    ) -> PyResult<()> {
        let arrays = Arrays {
            obs,
            rewards,
            terminated,
            truncated,
            stats,
        };
        self.call(py, None, arrays)
    }

    /// One step of every team: `actions` (num_envs, agents) uint8 ids. The
    /// results go into the given arrays: `obs` as in [`Self::observe`],
    /// `rewards` (num_envs, agents) float32, `terminated` and `truncated`
    /// (num_envs,) bool, `stats` (num_envs, 4) float64 (AMD, success,
    /// coverage, team steps of an episode that ended on this step, NaN
    /// otherwise).
    #[allow(clippy::too_many_arguments)]
    fn step(
        &mut self,
        py: Python<'_>,
        actions: PyReadonlyArray2<'_, u8>,
        obs: &Bound<'_, PyAny>,
        rewards: &Bound<'_, PyArray2<f32>>,
        terminated: &Bound<'_, PyArray1<bool>>,
        truncated: &Bound<'_, PyArray1<bool>>,
        stats: &Bound<'_, PyArray2<f64>>,
    ) -> PyResult<()> {
        let (n, k) = (self.envs.len(), self.cfg.agents);
        if actions.shape() != [n, k] {
            return Err(PyValueError::new_err(format!(
                "actions: shape {:?}, expected [{n}, {k}]",
                actions.shape()
            )));
        }
        let ids = actions
            .as_slice()
            .map_err(|_| PyValueError::new_err("actions: not C-contiguous"))?
            .to_vec();
        if let Some(bad) = ids.iter().find(|&&a| a as usize >= Action::COUNT) {
            return Err(PyValueError::new_err(format!(
                "actions: {bad} is not one of 0 up, 1 down, 2 left, 3 right"
            )));
        }
        let arrays = Arrays {
            obs,
            rewards,
            terminated,
            truncated,
            stats,
        };
        self.call(py, Some(&ids), arrays)
    }
}

/// A built-in planner or a trained policy, acting on a [`Team`].
#[pyclass(module = "cmappo._core")]
pub struct Policy {
    source: PolicySource,
    name: String,
    /// The policy of the current episode (rebuilt by `begin`).
    current: Mutex<Box<dyn TeamPolicy>>,
    /// A learned policy's network, for `logits`.
    net: Option<Mutex<NetPolicy>>,
    actions: Vec<Action>,
}

impl std::fmt::Debug for Policy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Policy")
            .field("name", &self.name)
            .finish_non_exhaustive()
    }
}

fn poisoned<T>(_: T) -> PyErr {
    PyRuntimeError::new_err("the policy was left inconsistent by an earlier error")
}

#[pymethods]
impl Policy {
    /// A built-in planner by name (`learner eval --policy` names), with
    /// optional parameters (`learner eval --planner-*`).
    #[staticmethod]
    #[pyo3(signature = (name, beta = None, range = None, cluster = None, tie_break = None, leftover = None))]
    fn planner(
        name: &str,
        beta: Option<f64>,
        range: Option<usize>,
        cluster: Option<usize>,
        tie_break: Option<&str>,
        leftover: Option<&str>,
    ) -> PyResult<Self> {
        let b: Baseline = name
            .parse()
            .map_err(|e| PyValueError::new_err(format!("name: {e}")))?;
        let params = PlannerParams {
            beta,
            range,
            cluster,
            tie_break: tie_break
                .map(str::parse)
                .transpose()
                .map_err(|e| PyValueError::new_err(format!("tie_break: {e}")))?,
            leftover: leftover
                .map(str::parse)
                .transpose()
                .map_err(|e| PyValueError::new_err(format!("leftover: {e}")))?,
            samples: None,
        };
        let source = PolicySource::Baseline(b, params);
        Ok(Self {
            name: source.name(),
            current: Mutex::new(source.build(0)),
            net: None,
            source,
            actions: Vec::new(),
        })
    }

    /// A trained policy from a checkpoint, run or model directory, for maps
    /// of `height` x `width`; `greedy` takes the most likely action instead
    /// of sampling.
    #[staticmethod]
    #[pyo3(signature = (path, height = 20, width = 20, greedy = false))]
    fn load(path: &str, height: usize, width: usize, greedy: bool) -> PyResult<Self> {
        if !Path::new(path).exists() {
            return Err(PyOSError::new_err(format!("path: {path} does not exist")));
        }
        // A planner's name is not a path: only checkpoints load here.
        checkpoint::resolve(Path::new(path))
            .map_err(|e| PyValueError::new_err(format!("path: {e}")))?;
        let mode = if greedy {
            ActionMode::Greedy
        } else {
            ActionMode::Sample
        };
        let source = PolicySource::open(path, mode, height, width)
            .map_err(|e| PyValueError::new_err(format!("path: {e}")))?;
        let net = match &source {
            // A goal-level model scores goals, not moves: no move logits.
            PolicySource::Learned { model, .. } if model.preset.goal_level() => None,
            PolicySource::Learned { model, .. } => {
                Some(Mutex::new(NetPolicy::new(Arc::clone(model), greedy, 0)))
            }
            PolicySource::Baseline(..) => None,
        };
        Ok(Self {
            name: source.name(),
            current: Mutex::new(source.build(0)),
            net,
            source,
            actions: Vec::new(),
        })
    }

    /// Starts an episode: the policy is rebuilt with `seed` (default: the
    /// seed `learner eval` gives it in the team's episode, so that the
    /// episode plays as in eval) and reads the episode's settings.
    #[pyo3(signature = (team, seed = None))]
    fn begin(&self, team: &Team, seed: Option<u64>) -> PyResult<()> {
        let seed =
            seed.unwrap_or_else(|| policy_seed(team.seed, team.env.agents(), team.cfg.map_kind));
        let mut p = self.source.build(seed);
        p.begin(&team.env);
        *self.current.lock().map_err(poisoned)? = p;
        Ok(())
    }

    /// One action id per agent for the team's current state.
    fn act(&mut self, team: &Team) -> PyResult<Vec<usize>> {
        self.actions.clear();
        self.actions.resize(team.env.agents(), Action::Up);
        self.current
            .lock()
            .map_err(poisoned)?
            .act(team.env.observation(), &mut self.actions);
        Ok(self.actions.iter().map(|&a| a as usize).collect())
    }

    /// A learned policy's logits, (agents, 4) float32, with the features
    /// its preset needs computed from the team map.
    fn logits<'py>(&self, py: Python<'py>, team: &Team) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let Some(net) = &self.net else {
            let what = match self.source.kind() {
                PolicyKind::GoalLevel => "a goal-level policy: it scores goals, not moves, and",
                _ => "a planner: it",
            };
            return Err(PyValueError::new_err(format!(
                "{} is {what} has no move logits",
                self.name
            )));
        };
        let l = net
            .lock()
            .map_err(poisoned)?
            .logits(team.env.observation())
            .map_err(|e| PyValueError::new_err(format!("team: {e}")))?;
        let a =
            Array2::from_shape_vec((team.env.agents(), Action::COUNT), l).map_err(value_error)?;
        Ok(a.into_pyarray(py))
    }

    #[getter]
    fn name(&self) -> &str {
        &self.name
    }
    /// planner, learned, hybrid, goal-level or oracle (DESIGN.md section 10).
    #[getter]
    fn kind(&self) -> &'static str {
        self.source.kind().name()
    }
    /// One line on what the policy is.
    fn describe(&self) -> String {
        self.source.describe()
    }
}

/// The names of the built-in planners.
#[pyfunction]
fn planners() -> Vec<&'static str> {
    Baseline::ALL.iter().map(|b| b.name()).collect()
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Team>()?;
    m.add_class::<VecEnv>()?;
    m.add_class::<Policy>()?;
    m.add_function(wrap_pyfunction!(planners, m)?)?;
    m.add("CHANNELS", CHANNELS)?;
    m.add("STATS", STATS)?;
    Ok(())
}
