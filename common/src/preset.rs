//! The network presets as data (DESIGN.md section 4): which input a preset
//! reads, its shapes and its layer sizes, and the encoding of a team step
//! into that input. No tensors here: the Candle networks built from these
//! shapes are in the `cmappo-nn` crate.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::bfs::Bfs;
use crate::error::CommonError;
use crate::obs::{CHANNELS, CompactObs, PAPER_SIDE};

/// Which network shapes a run uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum ModelPreset {
    /// The paper's network on 5 x 84 x 84 upsampled input.
    Paper,
    /// A small network on the grid-native 5 x H x W input, sized for CPUs.
    #[default]
    Grid,
    /// The `grid` network on the same 5 x H x W channels centred on the
    /// agent (a torus, [`CompactObs::encode_agent_centered`]): the same
    /// cost, and what the agent should do next no longer depends on where
    /// it stands.
    Ego,
    /// The `ego` network with a sixth input channel, the frontier progress
    /// of every cell relative to the agent's
    /// ([`CompactObs::encode_agent_window_field`]), centred like the other
    /// five: the same torso, one more input plane.
    #[serde(rename = "ego-frontier")]
    EgoFrontier,
    /// The `ego-frontier` network whose progress plane counts only the
    /// frontier cells the agent owns, those no team-mate is nearer
    /// ([`CompactObs::owned_frontier_distances`]); with one agent it is
    /// `ego-frontier`.
    #[serde(rename = "ego-voronoi")]
    EgoVoronoi,
    /// A value-iteration network (Tamar et al. 2016) on the `grid` input
    /// (the five planes, the map's own frame): a small convolution turns
    /// the planes into a reward map, a recurrent 3 x 3 convolution with a
    /// maximum over channels propagates it through the grid for
    /// [`VinSpec::iterations`] steps, and the policy reads the result at the
    /// agent's cell (found by the self plane) and at its four neighbours;
    /// moves into what the planes show as a known wall, a team-mate or the
    /// grid's edge are masked. Nothing in it is a planner's output: the
    /// reward map, the propagation and the readout are all learned, and the
    /// mask reads two planes at the four neighbouring cells. The value and
    /// ICM networks are the `grid` network's.
    Vin,
    /// The `vin` network with value that travels far: 60 iterations instead
    /// of 30, and each channel's 3 x 3 kernel on V constrained to a discount
    /// in (0, 1) times a softmax over the nine taps ([`VinSpec::discounted`]),
    /// so that the recurrence can neither amplify V nor let it fade faster
    /// than its learned discount.
    #[serde(rename = "vin-far")]
    VinFar,
    /// The `vin-far` value iteration read out alone: the policy sees Q at
    /// its cell and V at its four neighbours, not the convolution features
    /// there ([`VinSpec::local_features`] off), so what it does must come
    /// through the propagated value; and each channel's kernel on V starts
    /// as one of the four moves ([`VinSpec::move_prior`]), the grid's
    /// transition model, while the reward map starts at zero and is learned.
    #[serde(rename = "vin-pure")]
    VinPure,
    /// A max-plus value-iteration network ([`PathSpec`]): two 3 x 3
    /// convolutions over the five planes give each cell a learned goal
    /// value and a learned step cost, a recurrence over the four moves
    /// spreads the goal values along the cheapest paths (so it can learn
    /// minus the path length to the nearest cell worth going to), and the
    /// move logits read the value at the agent's four neighbours. Nothing
    /// a planner computes enters: which cells are goals and what a cell
    /// costs to cross are learned from the reward.
    #[serde(rename = "vin-path")]
    VinPath,
    /// The `vin-path` policy with a critic of the same kind
    /// ([`PathSpec::critic`]): its own convolutions, goal and cost maps and
    /// recurrence, read out at the agent's cell, plus the grid's mean
    /// features; the ICM stays the `grid` network's.
    #[serde(rename = "vin-path-critic")]
    VinPathCritic,
    /// The `vin-path` policy whose recurrence reads the known-wall plane as
    /// the move mask does ([`PathSpec::walls`]): a known wall costs
    /// [`WALL_COST`] to cross, so no goal value leaks through one.
    #[serde(rename = "vin-path-walls")]
    VinPathWalls,
    /// The `vin-path-walls` policy with goal values that reach across the
    /// whole grid: a goal range 2 K of 400 (K = 200), step costs bounded
    /// to at most [`PATH_MAX_COST`] ([`PathSpec::bounded_cost`]), and a
    /// recurrence that runs until its values settle
    /// ([`PathSpec::converge`]). So a goal's value reaches every cell within
    /// 200 moves of it, where `vin-path-walls` reaches 2K / C: about 40
    /// moves with the costs of 2.5 to 3 that training gave it, beyond which
    /// every value is the floor and the policy has nothing to climb. The
    /// same parameters as `vin-path-walls`.
    #[serde(rename = "vin-path-far")]
    VinPathFar,
    /// A goal-level policy (DESIGN.md section 10, kind `goal-level`): each
    /// decision is a pointer over the agent's candidate goals (frontier
    /// clusters, [`crate::goals::candidates`]) from a Transformer encoder
    /// that attends across the candidates and the team's agents
    /// ([`GoalNetSpec`]); a shortest path on the team map walks to the
    /// chosen goal. The value network (a centralised critic on the team map
    /// and every agent's position) and the ICM are the `grid` networks on
    /// the five planes.
    Goals,
    /// The `goals` policy with a privileged critic (DESIGN.md section 10,
    /// the issue's "a critic that also sees privileged training-time
    /// information"): the value network (and the ICM) read a sixth plane,
    /// the cells that are free on the true map and not yet seen by the
    /// team ([`Segment::true_free`](crate::trajectory::Segment)), which
    /// the actors send with every segment of such a run. The policy is the
    /// `goals` network on the same candidates: nothing privileged reaches
    /// a decision, and acting (eval, export, Python) is the same.
    #[serde(rename = "goals-privileged")]
    GoalsPrivileged,
    /// The `goals` policy with two pointer networks of the same sizes
    /// ([`GoalNetSpec::alone`]): one scores the decisions of an agent
    /// without team-mates, the other those of a team, so that what a lone
    /// agent learns (its standing imitation, its returns) moves none of the
    /// parameters a team decides with. One network runs per decision:
    /// acting costs what `goals` costs. Critic, ICM, candidates and wire are
    /// the `goals` preset's.
    #[serde(rename = "goals-alone")]
    GoalsAlone,
    /// `goals-alone` whose candidate tokens also embed each candidate's
    /// patch: the team map in the 9 x 9 window around its anchor
    /// ([`crate::goals::GoalConfig::patch`] 4, two 0/1 channels per cell),
    /// through a dense layer added to the candidate embedding
    /// ([`GoalNetSpec::patch`]), so that a candidate's token shows what the
    /// team has seen beyond it. The patch layers start at zero: a warm
    /// start from a `goals-alone` model scores every decision as that model
    /// did. Critic, ICM and wire are the `goals` preset's.
    #[serde(rename = "goals-patch")]
    GoalsPatch,
}

/// Which frontier-distance field a preset's progress plane reads (and the
/// learner's frontier shaping, when it is on).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrontierField {
    /// One field for the team: every frontier cell
    /// ([`CompactObs::frontier_distances`]).
    Nearest,
    /// One field per agent: the frontier cells it owns
    /// ([`CompactObs::owned_frontier_distances`]).
    Owned,
}

impl FrontierField {
    /// Fills `out` with the step's fields: `H * W` values for `Nearest`,
    /// `agents * H * W` for `Owned`.
    pub fn compute(self, obs: &CompactObs<'_>, bfs: &mut Bfs, out: &mut Vec<u32>) {
        match self {
            FrontierField::Nearest => {
                obs.frontier_distances(bfs);
                out.clear();
                out.extend_from_slice(&bfs.dist);
            }
            FrontierField::Owned => obs.owned_frontier_distances(bfs, out),
        }
    }

    /// Agent `agent`'s field among `fields` (as [`Self::compute`] left
    /// them) for a grid of `cells` cells.
    pub fn of(self, fields: &[u32], agent: usize, cells: usize) -> &[u32] {
        match self {
            FrontierField::Nearest => &fields[..cells],
            FrontierField::Owned => &fields[agent * cells..(agent + 1) * cells],
        }
    }

    /// Fields per team step of `agents` agents.
    pub fn per_step(self, agents: usize) -> usize {
        match self {
            FrontierField::Nearest => 1,
            FrontierField::Owned => agents,
        }
    }
}

/// Everything that differs between the network presets, as data: one row of
/// [`PRESETS`] per [`ModelPreset`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PresetSpec {
    pub preset: ModelPreset,
    pub name: &'static str,
    /// A fixed input side (the `paper` network's 84 x 84 upsampling);
    /// `None`: the grid's own size.
    pub side: Option<usize>,
    /// The input is centred on the agent (a torus), so a larger map can be
    /// seen through a window of the trained size.
    pub centred: bool,
    /// The field of the extra frontier-progress plane, if the preset has one.
    pub field: Option<FrontierField>,
    /// Convolutions as (out channels, kernel, stride, padding).
    pub convs: &'static [(usize, usize, usize, usize)],
    /// Hidden fully connected layers.
    pub hidden: &'static [usize],
    /// The policy is a value-iteration network of these sizes instead of
    /// `convs` and `hidden` (which the value and ICM networks keep).
    pub vin: Option<VinSpec>,
    /// The policy is a max-plus value-iteration network of these sizes.
    pub path: Option<PathSpec>,
    /// The policy is a goal-level pointer network of these sizes.
    pub goals: Option<GoalNetSpec>,
}

/// Sizes of the [`ModelPreset::VinPath`] policy
/// (`cmappo_nn::nets::PathNet`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PathSpec {
    /// Channels of the two 3 x 3 convolutions that read the planes.
    pub features: usize,
    /// K: the recurrence steps (how many cells a goal's value travels; with
    /// [`Self::converge`] the least of them) and the goal range 2 K.
    pub iterations: usize,
    /// Width of the hidden layer of the readout.
    pub hidden: usize,
    /// The critic is a max-plus value-iteration network too
    /// (`cmappo_nn::nets::PathValueNet`) instead of the `grid` CNN.
    pub critic: bool,
    /// The cells the planes show as known walls cost
    /// [`WALL_COST`] to cross in the recurrence (the move mask's reading of
    /// the planes, applied to the values as well as to the moves).
    pub walls: bool,
    /// The recurrence runs to its fixed point (at most one step per cell of
    /// the grid, the longest a shortest path can be) instead of
    /// `iterations` steps; `iterations` still sets the goal range 2 K.
    pub converge: bool,
    /// The step cost is `C_min + (PATH_MAX_COST - C_min) sigmoid(u')`
    /// instead of `softplus(u') + C_min`: no cell costs more than
    /// [`PATH_MAX_COST`] (known walls apart), so the goal range bounds how
    /// far a value travels from below, 2 K / [`PATH_MAX_COST`] moves.
    pub bounded_cost: bool,
}

/// The largest step cost of a [`PathSpec::bounded_cost`] network.
pub const PATH_MAX_COST: f32 = 2.0;

impl PathSpec {
    /// Recurrence steps on an `h` x `w` grid: `iterations`, or with
    /// [`Self::converge`] enough to settle every value (the op stops at
    /// the fixed point, so the steps actually run are fewer).
    pub fn steps(&self, h: usize, w: usize) -> usize {
        if self.converge {
            self.iterations.max(h * w)
        } else {
            self.iterations
        }
    }
}

/// The step cost a known wall adds in a [`PathSpec::walls`] recurrence:
/// more than any goal value's range (2 K), so no value crosses a wall.
pub const WALL_COST: f32 = 1000.0;

/// Sizes of the [`ModelPreset::Goals`] policy: tokens (candidates and
/// agents, [`crate::goals::GOAL_FEATURES`] / [`crate::goals::AGENT_FEATURES`]
/// each) embedded to `width`, `layers` pre-norm Transformer blocks of
/// `heads` heads and a `ffn`-wide feed-forward, then a two-layer scorer per
/// candidate token.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GoalNetSpec {
    pub width: usize,
    pub heads: usize,
    pub layers: usize,
    pub ffn: usize,
    /// A second network of the same sizes (tensors `alone.*`) scores the
    /// decisions of an agent without team-mates (one agent token), the
    /// first one every other decision: the two share no parameter, so what
    /// the loss asks of a lone agent moves nothing a team decides with.
    pub alone: bool,
    /// Radius of the candidates' patches the candidate embedding takes
    /// ([`crate::goals::GoalConfig::patch`], which must equal it); 0: none.
    pub patch: usize,
}

/// Sizes of the [`ModelPreset::Vin`] policy.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct VinSpec {
    /// Channels of the two 3 x 3 convolutions that read the planes.
    pub features: usize,
    /// Channels of the Q map (the maximum is taken over them).
    pub channels: usize,
    /// Value-iteration steps: how many cells a reward travels.
    pub iterations: usize,
    /// Width of the hidden layer after the readout.
    pub hidden: usize,
    /// The kernel on V is `sigmoid(d_a) * softmax(w_a)` over its nine taps
    /// (a learned discount `d_a` per channel) instead of free weights.
    pub discounted: bool,
    /// The readout holds the convolution features at the agent's cell.
    pub local_features: bool,
    /// With `discounted`: channel a's softmax logits on V start with
    /// [`MOVE_PRIOR`] at the tap of move a (up, down, left, right), so the
    /// kernels begin as the four one-cell shifts.
    pub move_prior: bool,
}

impl GoalNetSpec {
    /// Multiply-adds x 2 of one decision over `cands` candidates and
    /// `agents` agents: embeddings, per block the q/k/v/out projections,
    /// the scores and their weighted sum, the feed-forward; the scorer.
    pub fn flops(&self, cands: usize, agents: usize) -> u64 {
        let t = (cands + agents) as u64;
        let (d, f) = (self.width as u64, self.ffn as u64);
        let embed = 2 * t * 8 * d;
        let block = 2 * t * 4 * d * d + 2 * 2 * t * t * d + 2 * 2 * t * d * f;
        let score = 2 * cands as u64 * (d * d + d);
        let patch = 2 * cands as u64 * crate::goals::patch_len(self.patch) as u64 * d;
        embed + patch + self.layers as u64 * block + score
    }
}

/// The logit added at a channel's move tap by [`VinSpec::move_prior`]:
/// softmax gives that tap e^4 / (e^4 + 8) = 0.87 of the channel's weight.
pub const MOVE_PRIOR: f32 = 4.0;

impl VinSpec {
    /// Readout features per agent: Q at the agent's cell, V at its four
    /// neighbours, the features at its cell.
    pub fn readout(&self) -> usize {
        self.channels
            + crate::env::Action::COUNT
            + if self.local_features {
                self.features
            } else {
                0
            }
    }
}

const PAPER_CONVS: &[(usize, usize, usize, usize)] = &[(16, 8, 4, 0), (32, 4, 2, 0), (32, 4, 2, 0)];
const GRID_CONVS: &[(usize, usize, usize, usize)] = &[(16, 3, 2, 1), (32, 3, 2, 1)];

/// The goal network of `goals` and `goals-privileged` (one network: the
/// privileged preset differs only in its critic's input).
const GOAL_NET: GoalNetSpec = GoalNetSpec {
    width: 32,
    heads: 2,
    layers: 2,
    ffn: 64,
    alone: false,
    patch: 0,
};

/// [`GOAL_NET`] with its second network for a team of one
/// ([`ModelPreset::GoalsAlone`]).
const GOAL_NET_ALONE: GoalNetSpec = GoalNetSpec {
    alone: true,
    ..GOAL_NET
};

/// [`GOAL_NET_ALONE`] with patches of radius 4 ([`ModelPreset::GoalsPatch`]).
const GOAL_NET_PATCH: GoalNetSpec = GoalNetSpec {
    patch: 4,
    ..GOAL_NET_ALONE
};

/// The presets, in the order of [`ModelPreset`]'s variants.
pub const PRESETS: [PresetSpec; 16] = [
    PresetSpec {
        preset: ModelPreset::Paper,
        name: "paper",
        side: Some(PAPER_SIDE),
        centred: false,
        field: None,
        convs: PAPER_CONVS,
        hidden: &[256, 256],
        vin: None,
        path: None,
        goals: None,
    },
    PresetSpec {
        preset: ModelPreset::Grid,
        name: "grid",
        side: None,
        centred: false,
        field: None,
        convs: GRID_CONVS,
        hidden: &[128],
        vin: None,
        path: None,
        goals: None,
    },
    PresetSpec {
        preset: ModelPreset::Ego,
        name: "ego",
        side: None,
        centred: true,
        field: None,
        convs: GRID_CONVS,
        hidden: &[128],
        vin: None,
        path: None,
        goals: None,
    },
    PresetSpec {
        preset: ModelPreset::EgoFrontier,
        name: "ego-frontier",
        side: None,
        centred: true,
        field: Some(FrontierField::Nearest),
        convs: GRID_CONVS,
        hidden: &[128],
        vin: None,
        path: None,
        goals: None,
    },
    PresetSpec {
        preset: ModelPreset::EgoVoronoi,
        name: "ego-voronoi",
        side: None,
        centred: true,
        field: Some(FrontierField::Owned),
        convs: GRID_CONVS,
        hidden: &[128],
        vin: None,
        path: None,
        goals: None,
    },
    PresetSpec {
        preset: ModelPreset::Vin,
        name: "vin",
        side: None,
        centred: false,
        field: None,
        convs: GRID_CONVS,
        hidden: &[128],
        vin: Some(VinSpec {
            features: 16,
            channels: 4,
            iterations: 30,
            hidden: 64,
            discounted: false,
            local_features: true,
            move_prior: false,
        }),
        path: None,
        goals: None,
    },
    PresetSpec {
        preset: ModelPreset::VinFar,
        name: "vin-far",
        side: None,
        centred: false,
        field: None,
        convs: GRID_CONVS,
        hidden: &[128],
        vin: Some(VinSpec {
            features: 16,
            channels: 4,
            iterations: 60,
            hidden: 64,
            discounted: true,
            local_features: true,
            move_prior: false,
        }),
        path: None,
        goals: None,
    },
    PresetSpec {
        preset: ModelPreset::VinPure,
        name: "vin-pure",
        side: None,
        centred: false,
        field: None,
        convs: GRID_CONVS,
        hidden: &[128],
        vin: Some(VinSpec {
            features: 16,
            channels: 4,
            iterations: 60,
            hidden: 64,
            discounted: true,
            local_features: false,
            move_prior: true,
        }),
        path: None,
        goals: None,
    },
    PresetSpec {
        preset: ModelPreset::VinPath,
        name: "vin-path",
        side: None,
        centred: false,
        field: None,
        convs: GRID_CONVS,
        hidden: &[128],
        vin: None,
        path: Some(PathSpec {
            features: 16,
            iterations: 60,
            hidden: 32,
            critic: false,
            walls: false,
            converge: false,
            bounded_cost: false,
        }),
        goals: None,
    },
    PresetSpec {
        preset: ModelPreset::VinPathCritic,
        name: "vin-path-critic",
        side: None,
        centred: false,
        field: None,
        convs: GRID_CONVS,
        hidden: &[128],
        vin: None,
        path: Some(PathSpec {
            features: 16,
            iterations: 60,
            hidden: 32,
            critic: true,
            walls: false,
            converge: false,
            bounded_cost: false,
        }),
        goals: None,
    },
    PresetSpec {
        preset: ModelPreset::VinPathWalls,
        name: "vin-path-walls",
        side: None,
        centred: false,
        field: None,
        convs: GRID_CONVS,
        hidden: &[128],
        vin: None,
        path: Some(PathSpec {
            features: 16,
            iterations: 60,
            hidden: 32,
            critic: false,
            walls: true,
            converge: false,
            bounded_cost: false,
        }),
        goals: None,
    },
    PresetSpec {
        preset: ModelPreset::VinPathFar,
        name: "vin-path-far",
        side: None,
        centred: false,
        field: None,
        convs: GRID_CONVS,
        hidden: &[128],
        vin: None,
        path: Some(PathSpec {
            features: 16,
            iterations: 200,
            hidden: 32,
            critic: false,
            walls: true,
            converge: true,
            bounded_cost: true,
        }),
        goals: None,
    },
    PresetSpec {
        preset: ModelPreset::Goals,
        name: "goals",
        side: None,
        centred: false,
        field: None,
        convs: GRID_CONVS,
        hidden: &[128],
        vin: None,
        path: None,
        goals: Some(GOAL_NET),
    },
    PresetSpec {
        preset: ModelPreset::GoalsPrivileged,
        name: "goals-privileged",
        side: None,
        centred: false,
        field: None,
        convs: GRID_CONVS,
        hidden: &[128],
        vin: None,
        path: None,
        goals: Some(GOAL_NET),
    },
    PresetSpec {
        preset: ModelPreset::GoalsAlone,
        name: "goals-alone",
        side: None,
        centred: false,
        field: None,
        convs: GRID_CONVS,
        hidden: &[128],
        vin: None,
        path: None,
        goals: Some(GOAL_NET_ALONE),
    },
    PresetSpec {
        preset: ModelPreset::GoalsPatch,
        name: "goals-patch",
        side: None,
        centred: false,
        field: None,
        convs: GRID_CONVS,
        hidden: &[128],
        vin: None,
        path: None,
        goals: Some(GOAL_NET_PATCH),
    },
];

impl ModelPreset {
    /// The preset's row of [`PRESETS`].
    pub fn spec(self) -> &'static PresetSpec {
        &PRESETS[self as usize]
    }

    pub fn name(self) -> &'static str {
        self.spec().name
    }

    /// (height, width) of the network input for a grid of `h` x `w`.
    pub fn input_hw(self, h: usize, w: usize) -> (usize, usize) {
        self.spec().side.map_or((h, w), |s| (s, s))
    }

    /// Input planes per agent: the five 0/1 channels of [`crate::obs::Channel`],
    /// plus the frontier-progress plane for `ego-frontier` and `ego-voronoi`.
    pub fn channels(self) -> usize {
        CHANNELS + self.frontier_field().is_some() as usize + self.privileged() as usize
    }

    /// Whether the critic (and the ICM) read the privileged plane of
    /// [`ModelPreset::GoalsPrivileged`]: a training-time input the actors
    /// send and no policy reads.
    pub fn privileged(self) -> bool {
        matches!(self, ModelPreset::GoalsPrivileged)
    }

    /// The field the preset's progress plane reads, if it has one.
    pub fn frontier_field(self) -> Option<FrontierField> {
        self.spec().field
    }

    /// Whether the input is centred on the agent (a torus), so that a larger
    /// map can be seen through a window of the trained size.
    pub fn centred(self) -> bool {
        self.spec().centred
    }

    /// Floats of one agent's input.
    pub fn input_len(self, h: usize, w: usize) -> usize {
        let (ih, iw) = self.input_hw(h, w);
        self.channels() * ih * iw
    }

    /// Convolutions as (out channels, kernel, stride, padding).
    pub fn convs(self) -> &'static [(usize, usize, usize, usize)] {
        self.spec().convs
    }

    /// Hidden fully connected layers.
    pub fn hidden(self) -> &'static [usize] {
        self.spec().hidden
    }

    /// Output side of the conv stack for an input side.
    pub fn conv_out(self, mut h: usize, mut w: usize) -> (usize, usize) {
        for &(_, k, s, p) in self.convs() {
            h = (h + 2 * p - k) / s + 1;
            w = (w + 2 * p - k) / s + 1;
        }
        (h, w)
    }

    /// The value-iteration policy's sizes, for [`ModelPreset::Vin`].
    pub fn vin(self) -> Option<VinSpec> {
        self.spec().vin
    }

    /// The max-plus value-iteration policy's sizes, for
    /// [`ModelPreset::VinPath`].
    pub fn path(self) -> Option<PathSpec> {
        self.spec().path
    }

    /// The goal-level policy's sizes, for [`ModelPreset::Goals`].
    pub fn goal_net(self) -> Option<GoalNetSpec> {
        self.spec().goals
    }

    /// Whether the policy chooses goals (kind `goal-level`) instead of
    /// moves.
    pub fn goal_level(self) -> bool {
        self.spec().goals.is_some()
    }

    /// Multiply-adds x 2 of one forward pass of the policy network (for the
    /// goal-level policy: one decision of 16 candidates and 4 agents).
    pub fn policy_flops_per_sample(self, h: usize, w: usize) -> u64 {
        if let Some(g) = self.goal_net() {
            return g.flops(16, 4);
        }
        if let Some(p) = self.path() {
            let cells = (h * w) as u64;
            let (f, c) = (p.features as u64, self.channels() as u64);
            let convs = 2 * cells * 9 * (c * f + f * f) + 2 * cells * f * 2;
            let recurrence = 6 * cells * p.iterations as u64;
            let head = 2 * (4 * p.hidden + p.hidden * 4) as u64;
            return convs + recurrence + head;
        }
        let Some(v) = self.vin() else {
            return self.flops_per_sample(h, w);
        };
        let cells = (h * w) as u64;
        let (f, c) = (v.features as u64, self.channels() as u64);
        let convs = 2 * cells * 9 * (c * f + f * f) + 2 * cells * f;
        let vi = 2 * cells * v.channels as u64 * 9 * (1 + v.iterations as u64);
        let head = 2 * (v.readout() * v.hidden + v.hidden * crate::env::Action::COUNT) as u64;
        convs + vi + head
    }

    /// Multiply-adds x 2 of one forward pass of the conv network of the
    /// preset's `convs` and `hidden` (the policy, except for `vin`; the
    /// value network).
    pub fn flops_per_sample(self, h: usize, w: usize) -> u64 {
        let (mut ih, mut iw) = self.input_hw(h, w);
        let mut c = self.channels();
        let mut flops = 0u64;
        for &(oc, k, s, p) in self.convs() {
            ih = (ih + 2 * p - k) / s + 1;
            iw = (iw + 2 * p - k) / s + 1;
            flops += 2 * (ih * iw * oc * c * k * k) as u64;
            c = oc;
        }
        let mut n = c * ih * iw;
        for &hdn in self.hidden() {
            flops += 2 * (n * hdn) as u64;
            n = hdn;
        }
        flops + 2 * (n * crate::env::Action::COUNT) as u64
    }
}

impl fmt::Display for ModelPreset {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for ModelPreset {
    type Err = CommonError;
    fn from_str(s: &str) -> Result<Self, CommonError> {
        let want = s.trim().to_ascii_lowercase();
        PRESETS
            .iter()
            .find(|p| p.name == want)
            .map(|p| p.preset)
            .ok_or_else(|| CommonError::Preset(s.to_string()))
    }
}

/// Encodes every agent of a team step as network input, agent after agent,
/// into `out` (grid-native or upsampled to 84 x 84 by the preset).
pub fn encode_input(preset: ModelPreset, obs: &CompactObs<'_>, out: &mut [f32]) {
    match preset {
        ModelPreset::Grid
        | ModelPreset::Vin
        | ModelPreset::VinFar
        | ModelPreset::VinPure
        | ModelPreset::VinPath
        | ModelPreset::VinPathCritic
        | ModelPreset::VinPathWalls
        | ModelPreset::VinPathFar
        | ModelPreset::Goals
        | ModelPreset::GoalsPrivileged
        | ModelPreset::GoalsAlone
        | ModelPreset::GoalsPatch => obs.encode_team(out),
        ModelPreset::Ego => obs.encode_team_centered(out),
        ModelPreset::EgoFrontier => obs.encode_team_centered_field(out),
        ModelPreset::EgoVoronoi => obs.encode_team_centered_owned(out),
        ModelPreset::Paper => obs.encode_team_upsampled(PAPER_SIDE, out),
    }
}

/// Encodes agent `agent` of a team step as network input into `out`.
/// `frontier`: the agent's field of the preset's [`FrontierField`] when the
/// caller already has it (the learner computes them once per state for all
/// its passes); `ego-frontier` and `ego-voronoi` compute it otherwise, the
/// other presets do not read it.
pub fn encode_agent_input(
    preset: ModelPreset,
    obs: &CompactObs<'_>,
    agent: usize,
    frontier: Option<&[u32]>,
    out: &mut [f32],
) {
    match preset {
        ModelPreset::Grid
        | ModelPreset::Vin
        | ModelPreset::VinFar
        | ModelPreset::VinPure
        | ModelPreset::VinPath
        | ModelPreset::VinPathCritic
        | ModelPreset::VinPathWalls
        | ModelPreset::VinPathFar
        | ModelPreset::Goals
        | ModelPreset::GoalsPrivileged
        | ModelPreset::GoalsAlone
        | ModelPreset::GoalsPatch => obs.encode_agent(agent, out),
        ModelPreset::Ego => obs.encode_agent_centered(agent, out),
        ModelPreset::EgoFrontier | ModelPreset::EgoVoronoi => {
            let (h, w) = (obs.height, obs.width);
            match frontier {
                Some(dist) => obs.encode_agent_window_field(agent, h, w, dist, out),
                None => {
                    let field = preset.frontier_field().unwrap_or(FrontierField::Nearest);
                    let mut fields = Vec::new();
                    field.compute(obs, &mut Bfs::default(), &mut fields);
                    let dist = field.of(&fields, agent, h * w);
                    obs.encode_agent_window_field(agent, h, w, dist, out);
                }
            }
        }
        ModelPreset::Paper => obs.encode_agent_upsampled(agent, PAPER_SIDE, out),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vin_policy_flops() {
        // Worked by hand for 20 x 20: convolutions 2 x 400 x 9 x (5 x 16 +
        // 16 x 16) + the 1 x 1 map 2 x 400 x 16 = 2,432,000; value
        // iteration 2 x 400 x 4 x 9 x 31 = 892,800; readout FC 2 x (24 x 64
        // + 64 x 4) = 3,584.
        assert_eq!(ModelPreset::Vin.policy_flops_per_sample(20, 20), 3_328_384);
        // vin-far: the same but 2 x 400 x 4 x 9 x 61 = 1,756,800 for 60 steps.
        assert_eq!(
            ModelPreset::VinFar.policy_flops_per_sample(20, 20),
            2_432_000 + 1_756_800 + 3_584
        );
        assert_eq!(
            ModelPreset::Grid.policy_flops_per_sample(20, 20),
            ModelPreset::Grid.flops_per_sample(20, 20)
        );
    }

    #[test]
    fn goal_network_flops() {
        // Worked by hand for 16 candidates and 4 agents (t = 20 tokens),
        // width 32, feed-forward 64, 2 blocks: embeddings 2 x 20 x 8 x 32 =
        // 10,240; per block q/k/v/out 2 x 20 x 4 x 32^2 = 163,840, scores
        // and sums 2 x 2 x 20^2 x 32 = 51,200, feed-forward 2 x 2 x 20 x 32
        // x 64 = 163,840; scorer 2 x 16 x (32 x 32 + 32) = 33,792.
        assert_eq!(
            ModelPreset::Goals.policy_flops_per_sample(20, 20),
            10_240 + 2 * (163_840 + 51_200 + 163_840) + 33_792
        );
    }

    #[test]
    fn the_table_is_in_variant_order_and_names_round_trip() {
        for (i, p) in PRESETS.iter().enumerate() {
            assert_eq!(p.preset as usize, i, "{}", p.name);
            assert_eq!(p.name.parse::<ModelPreset>().unwrap(), p.preset);
            assert_eq!(p.preset.to_string(), p.name);
        }
        assert!("huge".parse::<ModelPreset>().is_err());
        // serde (config files, state.json) and the table agree on the names.
        for p in &PRESETS {
            assert_eq!(
                serde_json::to_string(&p.preset).unwrap(),
                format!("\"{}\"", p.name)
            );
        }
    }
}
