//! Helpers shared by the system tests: locating and starting the workspace binaries.
