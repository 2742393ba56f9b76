//! The access policy: for every route of `api()`, who may call it and what the audit log calls it.
//! One table, read by the guard (enforcement) and by the OpenAPI document (each operation's
//! `security` and its 401/403 answers); a unit test checks it covers exactly the router's routes.

use super::Role;

/// What a route needs of its caller.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Need {
    /// Anybody (signing in, the API's description).
    Public,
    /// A signed-in user or a token with at least this role.
    Role(Role),
    /// `POST /rigs/{rig}/{command}`: `estop` needs only a viewer (a safety stop is never gated by
    /// role), `stop` and `clear-trip` an operator.
    RigCommand,
}

impl Need {
    /// The role a request needs, given the route's `{command}` (for [`Need::RigCommand`]).
    pub fn role(self, command: Option<&str>) -> Option<Role> {
        match self {
            Need::Public => None,
            Need::Role(role) => Some(role),
            Need::RigCommand if command == Some("estop") => Some(Role::Viewer),
            Need::RigCommand => Some(Role::Operator),
        }
    }
}

/// One route's rule: its method and path as the router matches it.
#[derive(Debug, Clone, Copy)]
pub struct Rule {
    pub method: &'static str,
    pub path: &'static str,
    pub need: Need,
    /// The audit log's name for the action; `None` for reads and pure computations. For
    /// [`Need::RigCommand`] the command itself (`stop`, `estop`, `clear-trip`) is the action.
    pub audit: Option<&'static str>,
}

const fn rule(method: &'static str, path: &'static str, need: Need, audit: Option<&'static str>) -> Rule {
    Rule { method, path, need, audit }
}

const VIEWER: Need = Need::Role(Role::Viewer);
const OPERATOR: Need = Need::Role(Role::Operator);
const ADMIN: Need = Need::Role(Role::Admin);

/// Every `/api/v1` route (paths as `api()` nests them).
pub const RULES: &[Rule] = &[
    rule("GET", "/api/v1/openapi.json", Need::Public, None),
    rule("POST", "/api/v1/session", Need::Public, Some("sign_in")),
    rule("GET", "/api/v1/session", VIEWER, None),
    rule("DELETE", "/api/v1/session", VIEWER, Some("sign_out")),
    rule("PUT", "/api/v1/session/password", VIEWER, Some("password_set")),
    rule("GET", "/api/v1/rigs", VIEWER, None),
    rule("GET", "/api/v1/rigs/{rig}", VIEWER, None),
    rule("GET", "/api/v1/rigs/{rig}/live", VIEWER, None),
    rule("PUT", "/api/v1/rigs/{rig}/gains", OPERATOR, Some("gains")),
    // A pure computation, as /analysis: what a gain change would do now.
    rule("POST", "/api/v1/rigs/{rig}/gains/check", VIEWER, None),
    rule("POST", "/api/v1/rigs/{rig}/{command}", Need::RigCommand, Some("rig_command")),
    rule("GET", "/api/v1/rigs/{rig}/parameters", VIEWER, None),
    rule("PUT", "/api/v1/rigs/{rig}/parameters", ADMIN, Some("parameters")),
    rule("GET", "/api/v1/rigs/{rig}/lease", VIEWER, None),
    rule("POST", "/api/v1/rigs/{rig}/lease", OPERATOR, Some("lease_take")),
    rule("DELETE", "/api/v1/rigs/{rig}/lease", OPERATOR, Some("lease_release")),
    rule("GET", "/api/v1/presets", VIEWER, None),
    rule("POST", "/api/v1/experiments", OPERATOR, Some("launch")),
    rule("GET", "/api/v1/runs", VIEWER, None),
    rule("GET", "/api/v1/runs/{id}", VIEWER, None),
    rule("PATCH", "/api/v1/runs/{id}", OPERATOR, Some("run_edit")),
    rule("GET", "/api/v1/runs/{id}/samples", VIEWER, None),
    rule("GET", "/api/v1/runs/{id}/mcap", VIEWER, None),
    rule("GET", "/api/v1/runs/{id}/replay", VIEWER, None),
    rule("GET", "/api/v1/batches", VIEWER, None),
    rule("POST", "/api/v1/batches", OPERATOR, Some("batch")),
    rule("GET", "/api/v1/batches/{id}", VIEWER, None),
    // A pure computation (the pre-flight prediction): it changes nothing, so a viewer may ask.
    rule("POST", "/api/v1/analysis", VIEWER, None),
    rule("GET", "/api/v1/compare", VIEWER, None),
    rule("GET", "/api/v1/users", ADMIN, None),
    rule("POST", "/api/v1/users", ADMIN, Some("user_add")),
    rule("PATCH", "/api/v1/users/{name}", ADMIN, Some("user_change")),
    rule("GET", "/api/v1/tokens", ADMIN, None),
    rule("POST", "/api/v1/tokens", ADMIN, Some("token_create")),
    rule("DELETE", "/api/v1/tokens/{id}", ADMIN, Some("token_revoke")),
    rule("GET", "/api/v1/audit", ADMIN, None),
    rule("GET", "/api/v1/rigs/{rig}/queue", VIEWER, None),
    rule("POST", "/api/v1/rigs/{rig}/queue", OPERATOR, Some("queue_add")),
    rule("PATCH", "/api/v1/rigs/{rig}/queue/{item_id}", OPERATOR, Some("queue_move")),
    rule("DELETE", "/api/v1/rigs/{rig}/queue/{item_id}", OPERATOR, Some("queue_remove")),
    rule("POST", "/api/v1/rigs/{rig}/queue/pause", OPERATOR, Some("queue_pause")),
    rule("POST", "/api/v1/rigs/{rig}/queue/resume", OPERATOR, Some("queue_resume")),
    rule("POST", "/api/v1/rigs/{rig}/queue/abort", OPERATOR, Some("queue_abort")),
];

/// The rule of a matched route.
pub fn rule_for(method: &str, path: &str) -> Option<&'static Rule> {
    RULES.iter().find(|r| r.method == method && r.path == path)
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeSet;

    use super::*;

    /// Every operation of the router has exactly one rule, and every rule an operation: a new
    /// route cannot go without one.
    #[test]
    fn the_policy_covers_exactly_the_routes_of_the_router() {
        let (_, document) = crate::api().split_for_parts();
        let mut routes = BTreeSet::new();
        for (path, item) in &document.paths.paths {
            let item = serde_json::to_value(item).unwrap();
            for method in ["get", "put", "post", "delete", "patch"] {
                if item.get(method).is_some() {
                    routes.insert((method.to_uppercase(), path.clone()));
                }
            }
        }
        let rules: BTreeSet<_> = RULES.iter().map(|r| (r.method.to_string(), r.path.to_string())).collect();
        assert_eq!(rules.len(), RULES.len(), "a route has two rules");
        assert_eq!(routes, rules);
    }

    /// Every request that changes something is in the audit log, but for pure computations.
    #[test]
    fn every_state_changing_route_is_audited() {
        for rule in RULES {
            let pure = ["/api/v1/analysis", "/api/v1/rigs/{rig}/gains/check"];
            let changes = rule.method != "GET" && !pure.contains(&rule.path);
            assert_eq!(rule.audit.is_some(), changes, "{} {}", rule.method, rule.path);
        }
    }
}
