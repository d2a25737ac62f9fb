//! Every shipped profile loads, and each fitted one measures within 1 % absolute of its
//! stated loss rate over 10^6 packets.

use std::path::PathBuf;

use netem::pipeline::simulate;
use netem::Profile;

fn profiles() -> Vec<PathBuf> {
    let dir = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/netem"));
    let mut v = tomls(&dir);
    v.extend(tomls(&dir.join("netfi")));
    v
}

fn tomls(dir: &std::path::Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    v.sort();
    v
}

#[test]
fn every_shipped_profile_loads() {
    let all = profiles();
    assert!(all.len() >= 11, "{all:?}");
    for p in all {
        Profile::load(&p).unwrap_or_else(|e| panic!("{e}"));
    }
}

#[test]
fn fitted_profiles_measure_their_stated_loss() {
    let mut checked = 0;
    for name in ["loss-05", "loss-10", "loss-25", "loss-50"]
        .into_iter()
        .flat_map(|n| [n.to_string(), format!("netfi/{n}-netfi")])
    {
        let path =
            PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/netem")).join(format!("{name}.toml"));
        let p = Profile::load(&path).unwrap();
        let stated = p.meta.get("target_loss").and_then(|v| v.as_float()).expect("meta.target_loss");
        let r = simulate(&p, 1_000_000, 2_000_000);
        assert!((r.loss_rate - stated).abs() <= 0.01, "{name}: measured {} vs stated {stated}", r.loss_rate);
        assert_eq!(r.drops_by_cause.loss, r.dropped, "{name}: every drop is a model loss");
        checked += 1;
    }
    assert_eq!(checked, 8);
}
