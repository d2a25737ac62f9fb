//! Zenoh key expressions of every stream, parameterised by the session id.
//!
//! ```text
//! teleop/<session>/console/cmd        surgeon commands as sent by the console (relay input)
//! teleop/<session>/patient/cmd        surgeon commands as delivered to the patient (relay output)
//! teleop/<session>/patient/feedback   robot feedback, 100 Hz
//! teleop/<session>/patient/mode       mode events
//! teleop/<session>/patient/mp         the recognized motion primitive per arm, JSON
//! teleop/<session>/patient/status     the patient's live status for dashboards, JSON, 20 Hz
//! teleop/<session>/console/status     the console's live status (round trips), JSON, 2 Hz
//! teleop/<session>/console/reset      surgeon reset requests
//! teleop/<session>/console/abort      surgeon aborts of the autonomy (Long-Term Recovery)
//! teleop/<session>/netem/stats        relay statistics, JSON, once a second
//! ```
//!
//! Without a relay, point the patient at `console/cmd` (`patient-side --direct`).
//!
//! [`SessionKeys::grants`] says which [`Role`] puts and reads which key: the routers'
//! access-control list is made from it.

/// The keys of one session.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SessionKeys {
    pub console_cmd: String,
    pub patient_cmd: String,
    pub feedback: String,
    pub mode: String,
    pub recognized_mp: String,
    pub reset: String,
    pub abort: String,
    pub netem_stats: String,
    /// [`crate::status::PatientStatus`].
    pub patient_status: String,
    /// [`crate::status::ConsoleStatus`].
    pub console_status: String,
}

impl SessionKeys {
    pub fn new(session_id: u32) -> Self {
        Self::under(&format!("teleop/{session_id}"))
    }

    /// The keys of every session at once (`teleop/*/...`): key expressions for an
    /// access-control list that holds whatever the session id.
    pub fn any_session() -> Self {
        Self::under("teleop/*")
    }

    fn under(p: &str) -> Self {
        Self {
            console_cmd: format!("{p}/console/cmd"),
            patient_cmd: format!("{p}/patient/cmd"),
            feedback: format!("{p}/patient/feedback"),
            mode: format!("{p}/patient/mode"),
            recognized_mp: format!("{p}/patient/mp"),
            reset: format!("{p}/console/reset"),
            abort: format!("{p}/console/abort"),
            netem_stats: format!("{p}/netem/stats"),
            patient_status: format!("{p}/patient/status"),
            console_status: format!("{p}/console/status"),
        }
    }
}

/// Who takes part in a session, as an access-control list sees it: each role is one
/// identity (the common name of its certificate) with the keys it may put and subscribe to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Role {
    /// `master-console stream`.
    Console,
    /// `netem-relay run`.
    Relay,
    /// `patient-side run`.
    Patient,
    /// `master-console top` and `patient-side view`: reads everything a dashboard shows.
    Dashboard,
    /// A dashboard that may also send the surgeon's reset and abort (`top --allow-reset`).
    DashboardWithReset,
}

impl Role {
    pub const ALL: [Role; 5] = [Role::Console, Role::Relay, Role::Patient, Role::Dashboard, Role::DashboardWithReset];

    /// The identity: the common name (CN) of the role's certificate.
    pub fn identity(self) -> &'static str {
        match self {
            Role::Console => "console",
            Role::Relay => "relay",
            Role::Patient => "patient",
            Role::Dashboard => "dashboard",
            Role::DashboardWithReset => "dashboard-reset",
        }
    }
}

/// What one role may do on a session's keys: nothing else is granted.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Grants {
    /// Keys the role publishes on.
    pub puts: Vec<String>,
    /// Keys the role subscribes to.
    pub subscribes: Vec<String>,
}

impl SessionKeys {
    /// The keys `role` needs, and only those. This is the table the routers' access-control
    /// list is made from (`netem-relay router`), so the list follows the code's keys.
    pub fn grants(&self, role: Role) -> Grants {
        let k = |keys: &[&String]| keys.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        let dashboard_reads = [
            &self.feedback,
            &self.mode,
            &self.recognized_mp,
            &self.patient_status,
            &self.console_status,
            &self.netem_stats,
        ];
        match role {
            Role::Console => Grants {
                puts: k(&[&self.console_cmd, &self.reset, &self.abort, &self.console_status]),
                subscribes: k(&[&self.feedback, &self.mode]),
            },
            Role::Relay => {
                Grants { puts: k(&[&self.patient_cmd, &self.netem_stats]), subscribes: k(&[&self.console_cmd]) }
            }
            Role::Patient => Grants {
                puts: k(&[&self.feedback, &self.mode, &self.recognized_mp, &self.patient_status]),
                subscribes: k(&[&self.patient_cmd, &self.reset, &self.abort]),
            },
            Role::Dashboard => Grants { puts: vec![], subscribes: k(&dashboard_reads) },
            Role::DashboardWithReset => {
                Grants { puts: k(&[&self.reset, &self.abort]), subscribes: k(&dashboard_reads) }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_are_distinct_and_carry_the_session() {
        let k = SessionKeys::new(42);
        let all = [
            &k.console_cmd,
            &k.patient_cmd,
            &k.feedback,
            &k.mode,
            &k.recognized_mp,
            &k.reset,
            &k.abort,
            &k.netem_stats,
            &k.patient_status,
            &k.console_status,
        ];
        for (i, a) in all.iter().enumerate() {
            assert!(a.starts_with("teleop/42/"));
            for b in &all[i + 1..] {
                assert_ne!(a, b);
            }
        }
        assert_ne!(SessionKeys::new(1).console_cmd, SessionKeys::new(2).console_cmd);
    }

    #[test]
    fn only_the_console_commands_and_only_surgeon_roles_reset() {
        let k = SessionKeys::any_session();
        assert_eq!(k.console_cmd, "teleop/*/console/cmd");
        let who_puts = |key: &str| -> Vec<Role> {
            Role::ALL.into_iter().filter(|r| k.grants(*r).puts.iter().any(|p| p == key)).collect()
        };
        assert_eq!(who_puts(&k.console_cmd), [Role::Console]);
        assert_eq!(who_puts(&k.patient_cmd), [Role::Relay]);
        assert_eq!(who_puts(&k.feedback), [Role::Patient]);
        assert_eq!(who_puts(&k.reset), [Role::Console, Role::DashboardWithReset]);
        assert!(k.grants(Role::Dashboard).puts.is_empty());
    }

    #[test]
    fn every_key_put_has_a_reader_and_every_key_read_has_a_writer() {
        let k = SessionKeys::new(3);
        let all: Vec<Grants> = Role::ALL.into_iter().map(|r| k.grants(r)).collect();
        for g in &all {
            for p in &g.puts {
                assert!(all.iter().any(|h| h.subscribes.contains(p)), "nobody reads {p}");
            }
            for s in &g.subscribes {
                assert!(all.iter().any(|h| h.puts.contains(s)), "nobody writes {s}");
            }
        }
        let identities: std::collections::HashSet<_> = Role::ALL.into_iter().map(Role::identity).collect();
        assert_eq!(identities.len(), Role::ALL.len());
    }
}
