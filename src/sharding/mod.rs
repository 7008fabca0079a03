//! Sharding a bake across processes on NATS (issue 20). The server keeps its journal in
//! JetStream ([`crate::journal::nats`]); each [`worker`] follows it, bakes the same scene
//! through the same engine but accumulates only its shard of the tiles
//! ([`crate::atlas::shard`]; fixed, or held through a [`lease`]), and publishes those
//! tiles' exact fixed-point sums on the bus ([`bus`]); a front server started with `--shards N` accumulates nothing itself and serves
//! the tiles the workers publish ([`front`]), so its subscribers see what one process would
//! give them. Converged workers keep [`snapshot`]s of their shards, from which a worker that
//! takes a shard over starts; [`health`] serves a worker's `/healthz` and `/metrics`.

pub mod bus;
pub mod front;
pub mod health;
pub mod lease;
pub mod snapshot;
pub mod worker;
