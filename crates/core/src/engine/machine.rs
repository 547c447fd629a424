//! What the machine is: its CPU model and physical core count (the
//! default thread count, as onnxruntime's), and a one-line summary of the
//! engine's settings on it for `inspect --plan`, `bench` and the server's
//! metadata.

use std::collections::HashSet;

/// The CPU's model name (`/proc/cpuinfo`'s `model name`, or ARM's
/// implementer / part when that is all it says); `None` where unknown.
pub fn cpu_model() -> Option<String> {
    let info = std::fs::read_to_string("/proc/cpuinfo").ok()?;
    let field = |name: &str| {
        info.lines()
            .find(|l| l.split(':').next().is_some_and(|k| k.trim() == name))
            .and_then(|l| l.split_once(':'))
            .map(|(_, v)| v.trim().to_string())
            .filter(|v| !v.is_empty())
    };
    field("model name").or_else(|| {
        let part = field("CPU part")?;
        Some(format!(
            "ARM implementer {} part {part}",
            field("CPU implementer")?
        ))
    })
}

/// Physical cores this process may run on: distinct `(package, core)`
/// pairs of the CPUs in its affinity mask (`/sys/devices/system/cpu/cpuN/
/// topology`), so SMT siblings count once; `available_parallelism` where
/// the topology cannot be read (and never more than it, so a container's
/// CPU quota is honoured).
pub fn physical_cores() -> usize {
    let logical = std::thread::available_parallelism().map_or(1, |n| n.get());
    topology_cores().map_or(logical, |n| n.clamp(1, logical))
}

fn topology_cores() -> Option<usize> {
    let allowed = allowed_cpus()?;
    let read = |cpu: usize, what: &str| {
        std::fs::read_to_string(format!("/sys/devices/system/cpu/cpu{cpu}/topology/{what}"))
            .ok()
            .and_then(|s| s.trim().parse::<i64>().ok())
    };
    let mut cores = HashSet::new();
    for cpu in allowed {
        cores.insert((read(cpu, "physical_package_id")?, read(cpu, "core_id")?));
    }
    (!cores.is_empty()).then_some(cores.len())
}

/// The CPUs of this process's affinity mask, from `/proc/self/status`'s
/// `Cpus_allowed_list` (`0-3,8-11`).
fn allowed_cpus() -> Option<Vec<usize>> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let list = status
        .lines()
        .find_map(|l| l.strip_prefix("Cpus_allowed_list:"))?;
    parse_cpu_list(list.trim())
}

/// `0-3,8,10-11` -> `[0, 1, 2, 3, 8, 10, 11]`.
fn parse_cpu_list(list: &str) -> Option<Vec<usize>> {
    let mut cpus = Vec::new();
    for part in list.split(',').filter(|p| !p.is_empty()) {
        match part.split_once('-') {
            Some((a, b)) => cpus.extend(a.trim().parse::<usize>().ok()?..=b.trim().parse::<usize>().ok()?),
            None => cpus.push(part.trim().parse().ok()?),
        }
    }
    Some(cpus)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_lists_parse() {
        assert_eq!(
            parse_cpu_list("0-3,8,10-11").unwrap(),
            vec![0, 1, 2, 3, 8, 10, 11]
        );
        assert_eq!(parse_cpu_list("5").unwrap(), vec![5]);
        assert!(parse_cpu_list("a-b").is_none());
    }

    #[test]
    fn physical_cores_are_between_one_and_the_logical_count() {
        let n = physical_cores();
        assert!(n >= 1 && n <= std::thread::available_parallelism().map_or(1, |n| n.get()));
    }
}
