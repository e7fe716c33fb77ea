//! Across machines for real: every role in its own network namespace, joined by veth pairs to a
//! bridge in a hub namespace, as separate hosts on one LAN; zenohd in one namespace, the simulator
//! in another, each agent in its own, all connecting to the router's address. Loopback hides what
//! a network does; here a link can go down.
//!
//! Needs root (`ip netns`); where the namespaces cannot be made the tests say so on stderr and
//! return (`DMPC_REQUIRE_NETNS=1` makes that a failure instead).

use fleet_tests::{binary, read_summary, repo, tmp, ChildGuard};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Runs `ip ARGS`; whether it succeeded.
fn ip(args: &[&str]) -> bool {
    Command::new("ip")
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

/// Namespaces `{tag}h` (the hub with the bridge) and one per role, deleted on drop.
struct Lan {
    hub: String,
    /// (namespace, its veth end, its address)
    hosts: Vec<(String, String, String)>,
}

impl Lan {
    /// A LAN of `roles` hosts on 10.213.{net}.0/24; `None` (and a line on stderr saying why)
    /// where namespaces cannot be made here.
    fn new(tag: &str, roles: usize) -> Option<Lan> {
        let hub = format!("{tag}h");
        if !ip(&["netns", "add", &hub]) {
            let why = "cannot create network namespaces here (needs root and `ip netns`)";
            assert!(std::env::var("DMPC_REQUIRE_NETNS").is_err(), "{why}");
            eprintln!("SKIPPED: {why}");
            return None;
        }
        let mut lan = Lan {
            hub: hub.clone(),
            hosts: vec![],
        };
        let net = std::process::id() % 250;
        let ok = ip(&["-n", &hub, "link", "add", "br0", "type", "bridge"])
            && ip(&["-n", &hub, "link", "set", "br0", "up"]);
        assert!(ok, "bridge in {hub}");
        for i in 0..roles {
            let ns = format!("{tag}{i}");
            let (a, b) = (format!("{tag}{i}a"), format!("{tag}{i}b"));
            let addr = format!("10.213.{net}.{}", i + 1);
            let ok = ip(&["netns", "add", &ns])
                && ip(&["link", "add", &a, "type", "veth", "peer", "name", &b])
                && ip(&["link", "set", &a, "netns", &ns])
                && ip(&["link", "set", &b, "netns", &hub])
                && ip(&["-n", &hub, "link", "set", &b, "master", "br0"])
                && ip(&["-n", &hub, "link", "set", &b, "up"])
                && ip(&["-n", &ns, "addr", "add", &format!("{addr}/24"), "dev", &a])
                && ip(&["-n", &ns, "link", "set", &a, "up"])
                && ip(&["-n", &ns, "link", "set", "lo", "up"]);
            lan.hosts.push((ns.clone(), a, addr));
            assert!(ok, "host {ns}");
        }
        Some(lan)
    }

    /// A command run inside host `i`'s namespace.
    fn command(&self, i: usize, program: &std::path::Path) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", &self.hosts[i].0]).arg(program);
        c
    }

    fn addr(&self, i: usize) -> &str {
        &self.hosts[i].2
    }

    /// Takes host `i`'s link down or up.
    fn link(&self, i: usize, up: bool) {
        let (ns, dev, _) = &self.hosts[i];
        assert!(ip(&[
            "-n",
            ns,
            "link",
            "set",
            dev,
            if up { "up" } else { "down" }
        ]));
    }

    /// Waits until something listens on `addr:port`, as seen from host `from`.
    fn wait_listening(&self, from: usize, addr: &str, port: u16) {
        let deadline = Instant::now() + Duration::from_secs(20);
        let probe = format!("exec 3<>/dev/tcp/{addr}/{port}");
        while !Command::new("ip")
            .args(["netns", "exec", &self.hosts[from].0, "bash", "-c", &probe])
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success())
        {
            assert!(
                Instant::now() < deadline,
                "nothing listens on {addr}:{port}"
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

impl Drop for Lan {
    fn drop(&mut self) {
        for (ns, _, _) in &self.hosts {
            ip(&["netns", "del", ns]);
        }
        ip(&["netns", "del", &self.hub]);
    }
}

/// zenohd on host 0, the simulator on host 1 (with `sim_args`), agent i on host 2 + i.
struct Fleet {
    _router: ChildGuard,
    sim: ChildGuard,
    _agents: Vec<ChildGuard>,
}

fn start(lan: &Lan, fleet: &str, sim_args: &[&str], agent_args: &[&str], agents: u32) -> Fleet {
    let router_ep = format!("tcp/{}:7447", lan.addr(0));
    let zenohd = std::env::var("ZENOHD").unwrap_or_else(|_| "zenohd".into());
    let router = ChildGuard(
        lan.command(0, std::path::Path::new(&zenohd))
            .args(["-l", &router_ep, "--no-multicast-scouting"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("zenohd (.ci/run installs it)"),
    );
    lan.wait_listening(1, lan.addr(0), 7447);
    let client = ["-m", "client", "-e", &router_ep, "--no-multicast-scouting"];
    let sim = ChildGuard(
        lan.command(1, &binary("simulator"))
            .arg("--scenario")
            .arg(repo().join("scenarios/crossing2.toml"))
            .args(["--fleet", fleet])
            .args(sim_args)
            .args(client)
            .stdout(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let agents = (0..agents)
        .map(|id| {
            ChildGuard(
                lan.command(2 + id as usize, &binary("agent"))
                    .args(["--id", &id.to_string(), "--fleet", fleet])
                    .args(agent_args)
                    .args(client)
                    .stdout(Stdio::null())
                    .spawn()
                    .unwrap(),
            )
        })
        .collect();
    Fleet {
        _router: router,
        sim,
        _agents: agents,
    }
}

/// Lockstep across four hosts (router, simulator, two agents): the trajectories equal the
/// reference loop's bit for bit.
#[test]
fn across_namespaces_the_run_equals_the_reference() {
    let Some(lan) = Lan::new(&format!("dq{}", std::process::id() % 100_000), 4) else {
        return;
    };
    let (summary, trace, ref_trace) = (
        tmp("netns-lockstep.json"),
        tmp("netns-lockstep.csv"),
        tmp("netns-ref.csv"),
    );
    let scenario = repo().join("scenarios/crossing2.toml");
    let ok = Command::new(binary("fleet"))
        .arg("reference")
        .arg(&scenario)
        .arg("--trace")
        .arg(&ref_trace)
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert!(ok.success());
    let (summary_s, trace_s) = (summary.to_str().unwrap(), trace.to_str().unwrap());
    let mut f = start(
        &lan,
        "it-netns",
        &["--summary", summary_s, "--trace", trace_s],
        &[],
        2,
    );
    let status = f
        .sim
        .wait_for(Duration::from_secs(120))
        .expect("the run ended");
    assert!(status.success());
    let sum = read_summary(&summary);
    assert!(sum.success, "{}", sum.table());
    assert_eq!(
        std::fs::read_to_string(&trace).unwrap(),
        std::fs::read_to_string(&ref_trace).unwrap(),
        "across namespaces the run left the reference"
    );
}

/// Real time, agent 1's link down for 3 s and up again (a partition and its healing): its robot
/// is held while its commands cannot come, the other robot keeps clear, and agent 1 rejoins and
/// its robot arrives.
#[test]
fn a_partitioned_agent_stops_its_robot_and_rejoins_when_the_link_heals() {
    let Some(lan) = Lan::new(&format!("dp{}", std::process::id() % 100_000), 4) else {
        return;
    };
    let summary = tmp("netns-partition.json");
    let mut f = start(
        &lan,
        "it-netns-part",
        &[
            "--realtime",
            "--until",
            "arrived",
            "--summary",
            summary.to_str().unwrap(),
        ],
        // No timing flags: the agents take their waits from the real-time clock (225 ms).
        &[],
        2,
    );
    // Let the robots get going (start-up, then 3 s of driving), then cut agent 1 off.
    std::thread::sleep(Duration::from_secs(6));
    lan.link(3, false);
    std::thread::sleep(Duration::from_secs(3));
    lan.link(3, true);
    let sum = fleet_tests::ended_safely(&mut f.sim, &summary, Duration::from_secs(120), 2);
    // Held while cut off, the clock close to its beat: 26 held ticks in the 3 s, 0.6 s of stretch
    // (measured). With one fetch timeout shared by all the plans an agent fetched, the cut-off
    // agent's among them, it was 12 held ticks and 2.0 s.
    assert!(sum.watchdog_holds >= 17, "{}", sum.table());
}
