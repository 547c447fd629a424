//! `legible serve` end to end: a real server on a loopback port, a real
//! HTTP client. Tests assert behaviour, never speed: the engine gate holds
//! the engine where a test needs requests queued or in flight.

mod harness;

mod batching;
mod episodes;
mod errors;
mod grpc;
mod protocol;
mod repository;
mod sequences;
mod triton;
