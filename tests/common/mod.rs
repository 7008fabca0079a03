//! Helpers shared by the integration tests.

/// A proptest runner for the mutation tests with `default` cases; `KILN_FUZZ_CASES`
/// overrides the count for long local runs.
pub fn mutation_runner(default: u32) -> proptest::test_runner::TestRunner {
    let cases = std::env::var("KILN_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default);
    proptest::test_runner::TestRunner::new(proptest::test_runner::Config {
        cases,
        ..Default::default()
    })
}
