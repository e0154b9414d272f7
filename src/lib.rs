//! Examples, tests and benchmarks of the rayemb workspace.
