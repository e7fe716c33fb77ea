//! Key expressions: the neighbourhood lives in the keys an agent subscribes to.
//! Every key is `dmpc/{fleet}/...` (docs/design.md).

/// Builds the keys of one fleet.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Keys {
    prefix: String,
}

impl Keys {
    pub fn new(fleet: &str) -> Self {
        Keys {
            prefix: format!("dmpc/{fleet}"),
        }
    }
    pub fn prefix(&self) -> &str {
        &self.prefix
    }
    /// `dmpc/{fleet}/**`
    pub fn all(&self) -> String {
        format!("{}/**", self.prefix)
    }
    pub fn state(&self, id: u32) -> String {
        format!("{}/agent/{id}/state", self.prefix)
    }
    pub fn states(&self) -> String {
        format!("{}/agent/*/state", self.prefix)
    }
    pub fn cmd(&self, id: u32) -> String {
        format!("{}/agent/{id}/cmd", self.prefix)
    }
    pub fn cmds(&self) -> String {
        format!("{}/agent/*/cmd", self.prefix)
    }
    pub fn plan(&self, id: u32) -> String {
        format!("{}/agent/{id}/plan", self.prefix)
    }
    pub fn plans(&self) -> String {
        format!("{}/agent/*/plan", self.prefix)
    }
    /// The barrier selector: the cycle-`k` plan of agent `id`.
    pub fn plan_at_cycle(&self, id: u32, cycle: u64) -> String {
        format!("{}/agent/{id}/plan?cycle={cycle}", self.prefix)
    }
    pub fn goal(&self, id: u32) -> String {
        format!("{}/agent/{id}/goal", self.prefix)
    }
    pub fn event(&self, id: u32) -> String {
        format!("{}/agent/{id}/event", self.prefix)
    }
    /// Every agent's goal key (the simulator's catch-all for unknown ids).
    pub fn goals(&self) -> String {
        format!("{}/agent/*/goal", self.prefix)
    }
    /// Every agent's event key.
    pub fn events(&self) -> String {
        format!("{}/agent/*/event", self.prefix)
    }
    pub fn alive(&self, role: &str, id: &str) -> String {
        format!("{}/alive/{role}/{id}", self.prefix)
    }
    pub fn alive_role(&self, role: &str) -> String {
        format!("{}/alive/{role}/*", self.prefix)
    }
    pub fn sim_tick(&self) -> String {
        format!("{}/sim/tick", self.prefix)
    }
    pub fn sim_metrics(&self) -> String {
        format!("{}/sim/metrics", self.prefix)
    }
    pub fn sim_summary(&self) -> String {
        format!("{}/sim/summary", self.prefix)
    }
    /// The scenario served by the simulator, so that an agent needs only `--id` and an endpoint.
    pub fn sim_scenario(&self) -> String {
        format!("{}/sim/scenario", self.prefix)
    }
    /// A get here stops the run (as SIGINT would): the simulator replies `{ok, tick}`, publishes
    /// its final tick and summary, and the agents stop.
    pub fn sim_stop(&self) -> String {
        format!("{}/sim/stop", self.prefix)
    }
    /// Parses the agent id out of `dmpc/{fleet}/agent/{id}/...`.
    pub fn agent_id_of(&self, key: &str) -> Option<u32> {
        let rest = key.strip_prefix(&self.prefix)?.strip_prefix("/agent/")?;
        rest.split('/').next()?.parse().ok()
    }
    /// Parses the id out of `dmpc/{fleet}/alive/{role}/{id}`.
    pub fn alive_id_of(&self, key: &str) -> Option<u32> {
        key.rsplit('/').next()?.parse().ok()
    }
}

/// Reads `cycle=k` out of selector parameters (`;`-separated, zenoh 1.x).
pub fn cycle_param(params: &str) -> Option<u64> {
    params
        .split([';', '&'])
        .find_map(|kv| kv.strip_prefix("cycle=")?.parse().ok())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_and_parsing() {
        let k = Keys::new("demo");
        assert_eq!(k.plan_at_cycle(3, 12), "dmpc/demo/agent/3/plan?cycle=12");
        assert_eq!(k.events(), "dmpc/demo/agent/*/event");
        assert_eq!(k.goals(), "dmpc/demo/agent/*/goal");
        assert_eq!(k.agent_id_of(&k.event(4)), Some(4));
        assert_eq!(k.agent_id_of("dmpc/demo/agent/17/state"), Some(17));
        assert_eq!(k.agent_id_of("dmpc/other/agent/17/state"), None);
        assert_eq!(cycle_param("x=1;cycle=12"), Some(12));
        assert_eq!(cycle_param("cycle=abc"), None);
    }
}
