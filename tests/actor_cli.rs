//! The `actor` binary steps a pool of environments and reports on them.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests fail loudly

mod util;

use util::run;

const ACTOR: &str = env!("CARGO_BIN_EXE_actor");

#[test]
fn actor_runs_a_pool_locally() {
    let r = run(ACTOR, &["--envs", "4", "--steps", "400", "--agents", "1-3"]).success();
    let err = r.stderr();
    assert!(err.contains("actor finished"), "{err}");
    assert!(err.contains("agent_steps="), "{err}");
}

#[test]
fn actor_refuses_bad_arguments() {
    run(ACTOR, &["--agents", "3-1"]).failure_mentioning("--agents");
    run(ACTOR, &["--envs", "0"]).failure_mentioning("--envs");
    run(ACTOR, &["--maps", "cave"]).failure_mentioning("cave");
}
