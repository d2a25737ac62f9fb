//! The routers' access-control list, made from the keys module
//! ([`teleop_protocol::keys::SessionKeys::grants`]) so that it cannot drift from the keys the
//! nodes use. Default deny; each identity (the common name of its mTLS certificate) gets only
//! its role's keys:
//!
//! - a key a role **puts**: `put` from it (ingress), and the subscriber declarations on that key
//!   sent to it (egress), without which its publisher would see no subscriber and send nothing;
//! - a key a role **subscribes to**: its `declare_subscriber` (ingress), and the `put`s on that
//!   key sent to it (egress).
//!
//! Routers (their own identities) forward everything under `teleop/**` between them. Anything
//! else, from anyone, is denied: an unknown identity matches no subject and gets the default.
//! The shape is zenoh's `access_control` section (zenoh's DEFAULT_CONFIG.json5 documents it).

use serde_json::{json, Value};
use teleop_protocol::keys::{Role, SessionKeys};

/// Every message kind zenoh's ACL knows, granted between routers.
const ALL_MESSAGES: [&str; 9] = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
];

fn rule(id: String, messages: &[&str], flow: &str, keys: &[String]) -> Option<Value> {
    (!keys.is_empty())
        .then(|| json!({"id": id, "messages": messages, "flows": [flow], "permission": "allow", "key_exprs": keys}))
}

/// The rules of one role: their ids, and the rules themselves.
fn role_rules(keys: &SessionKeys, role: Role) -> Vec<Value> {
    let g = keys.grants(role);
    let id = role.identity();
    [
        rule(format!("{id}-puts"), &["put"], "ingress", &g.puts),
        rule(format!("{id}-puts-see-subscribers"), &["declare_subscriber"], "egress", &g.puts),
        rule(format!("{id}-subscribes"), &["declare_subscriber"], "ingress", &g.subscribes),
        rule(format!("{id}-receives"), &["put"], "egress", &g.subscribes),
    ]
    .into_iter()
    .flatten()
    .collect()
}

/// The `access_control` section for a router: default deny, [`Role::ALL`] with their grants
/// over every session (`teleop/*/...`), and `router_identities` forwarding `teleop/**`
/// between them.
pub fn access_control(router_identities: &[&str]) -> Value {
    let keys = SessionKeys::any_session();
    let mut rules = Vec::new();
    let mut subjects = Vec::new();
    let mut policies = Vec::new();
    for role in Role::ALL {
        let mine = role_rules(&keys, role);
        let ids: Vec<Value> = mine.iter().map(|r| r["id"].clone()).collect();
        rules.extend(mine);
        subjects.push(json!({"id": role.identity(), "cert_common_names": [role.identity()]}));
        policies.push(json!({"id": role.identity(), "rules": ids, "subjects": [role.identity()]}));
    }
    if !router_identities.is_empty() {
        rules.push(json!({"id": "routers-forward", "messages": ALL_MESSAGES, "flows": ["ingress", "egress"],
            "permission": "allow", "key_exprs": ["teleop/**"]}));
        subjects.push(json!({"id": "routers", "cert_common_names": router_identities}));
        policies.push(json!({"id": "routers", "rules": ["routers-forward"], "subjects": ["routers"]}));
    }
    json!({"enabled": true, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies})
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Whether the list lets the certificate common name `identity` do `message` on `key`.
    fn allowed(acl: &Value, identity: &str, message: &str, flow: &str, key: &str) -> bool {
        let list = |v: &Value| v.as_array().cloned().unwrap_or_default();
        let subjects: Vec<Value> = list(&acl["subjects"])
            .into_iter()
            .filter(|s| list(&s["cert_common_names"]).iter().any(|cn| cn == identity))
            .map(|s| s["id"].clone())
            .collect();
        let ids: Vec<Value> = list(&acl["policies"])
            .into_iter()
            .filter(|p| list(&p["subjects"]).iter().any(|s| subjects.contains(s)))
            .flat_map(|p| list(&p["rules"]))
            .collect();
        acl["rules"].as_array().into_iter().flatten().any(|r| {
            ids.contains(&r["id"])
                && r["messages"].as_array().is_some_and(|m| m.iter().any(|m| m == message))
                && r["flows"].as_array().is_some_and(|f| f.iter().any(|f| f == flow))
                && r["key_exprs"].as_array().is_some_and(|k| k.iter().any(|k| k == key))
        })
    }

    #[test]
    fn the_list_follows_the_keys_module() {
        let acl = access_control(&["router-a", "router-b"]);
        let k = SessionKeys::any_session();
        assert_eq!(acl["default_permission"], "deny");
        assert!(allowed(&acl, "console", "put", "ingress", &k.console_cmd));
        assert!(allowed(&acl, "console", "declare_subscriber", "egress", &k.console_cmd));
        assert!(!allowed(&acl, "console", "put", "ingress", &k.patient_cmd));
        assert!(allowed(&acl, "relay", "put", "ingress", &k.patient_cmd));
        assert!(allowed(&acl, "patient", "put", "egress", &k.patient_cmd));
        assert!(!allowed(&acl, "dashboard", "put", "ingress", &k.reset));
        assert!(allowed(&acl, "dashboard-reset", "put", "ingress", &k.reset));
        assert!(!allowed(&acl, "intruder", "put", "ingress", &k.console_cmd));
        assert!(allowed(&acl, "router-b", "put", "egress", "teleop/**"));
        // Every role's identity is a subject matched by its certificate's common name.
        for role in Role::ALL {
            let subject = acl["subjects"].as_array().unwrap().iter().find(|s| s["id"] == role.identity()).unwrap();
            assert_eq!(subject["cert_common_names"][0], role.identity());
        }
    }

    #[test]
    fn zenoh_accepts_the_list() {
        let mut config = zenoh::Config::default();
        config.insert_json5("access_control", &access_control(&["router-a"]).to_string()).unwrap();
        assert_eq!(config.get_json("access_control/default_permission").unwrap(), "\"deny\"");
    }
}
