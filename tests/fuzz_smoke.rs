//! The fuzz targets on stable, a short smoke run of each: the very bodies cargo-fuzz runs
//! (`rayemb_dev::fuzz`), given every seed, every input kept in `fuzz/regressions/TARGET` (the
//! findings of past fuzzing, each once a crash, an out-of-memory or a hang) and deterministic
//! mutations of the seeds. Every input must return (a panic fails the test) and the peak
//! resident set may grow by less than 256 MiB: no input here is over 1.1 MB, so more is an
//! allocation the bytes do not back (the series reader's 740 MB, before its fix). Not coverage-guided: the real runs are
//! `scripts/fuzz-run` (nightly), their results in docs/robustness.md.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use rayemb_dev::fuzz::{Seed, TARGETS, seeds};
use rayemb_dev::peak_resident_bytes;

/// Mutations tried per seed.
const MUTATIONS: usize = 60;

/// xorshift64: the mutations are the same on every run.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

/// One mutation of `seed`, of the kinds that break readers: flipped bytes, a cut, a length
/// field set to a huge or odd value, a repeated chunk, a splice of another seed.
fn mutate(seed: &[u8], other: &[u8], rng: &mut Rng) -> Vec<u8> {
    let mut b = seed.to_vec();
    if b.is_empty() {
        return vec![rng.next() as u8];
    }
    match rng.below(6) {
        0 => {
            for _ in 0..1 + rng.below(8) {
                let at = rng.below(b.len());
                b[at] = rng.next() as u8;
            }
        }
        1 => b.truncate(rng.below(b.len())),
        2 => {
            let values: [u32; 5] = [0xFFFF_FFFF, 0x7FFF_FFF0, 0, 0x8000_0000, 0x0001_0000];
            let v = values[rng.below(values.len())];
            // Early bytes more often: headers and length fields live there.
            let window = if rng.below(2) == 0 { 512 } else { usize::MAX };
            let at = rng.below(b.len().min(window));
            for (i, byte) in v.to_le_bytes().into_iter().enumerate() {
                if let Some(x) = b.get_mut(at + i) {
                    *x = byte;
                }
            }
        }
        3 => {
            let at = rng.below(b.len());
            let len = rng.below((b.len() - at).min(4096)) + 1;
            let chunk = b[at..at + len].to_vec();
            let to = rng.below(b.len());
            b.splice(to..to, chunk);
        }
        4 => {
            let cut = rng.below(b.len());
            let from = rng.below(other.len());
            b.truncate(cut);
            b.extend_from_slice(&other[from..]);
        }
        _ => {
            // JSON and text headers: a digit run, a bracket, a quote.
            let inserts: [&[u8]; 5] = [b"99999999999999999999", b"[", b"{", b"\"", b"-1e309"];
            let ins = inserts[rng.below(inserts.len())];
            let at = rng.below(b.len());
            b.splice(at..at, ins.iter().copied());
        }
    }
    b
}

#[test]
fn every_fuzz_target_survives_its_seeds_its_past_findings_and_mutations() {
    let all: Vec<Seed> = seeds().unwrap();
    let root = rayemb_dev::repo_root();
    let baseline = peak_resident_bytes();
    let mut rng = Rng(0x9E37_79B9_7F4A_7C15);
    for (target, run) in TARGETS {
        let mine: Vec<&Seed> = all.iter().filter(|s| s.target == target).collect();
        assert!(!mine.is_empty(), "no seed for {target}");
        let mut regressions = Vec::new();
        if let Ok(dir) = std::fs::read_dir(root.join("fuzz/regressions").join(target)) {
            for entry in dir {
                regressions.push(std::fs::read(entry.unwrap().path()).unwrap());
            }
        }
        let mut inputs = 0;
        for input in mine.iter().map(|s| &s.bytes).chain(&regressions) {
            run(input);
            inputs += 1;
        }
        for (k, seed) in mine.iter().enumerate() {
            let other = &mine[(k + 1) % mine.len()].bytes;
            for _ in 0..MUTATIONS {
                run(&mutate(&seed.bytes, other, &mut rng));
                inputs += 1;
            }
        }
        eprintln!(
            "{target}: {inputs} inputs ({} seeds, {} past findings), peak resident set so far {} MiB",
            mine.len(),
            regressions.len(),
            peak_resident_bytes().unwrap_or(0) >> 20
        );
    }
    if let (Some(a), Some(b)) = (baseline, peak_resident_bytes()) {
        eprintln!("peak resident set {} MiB, {} MiB before", b >> 20, a >> 20);
        assert!(b < a + (256 << 20), "the peak resident set grew by {} MiB", (b - a) >> 20);
    }
}

#[test]
fn mutations_change_their_seed_and_are_reproducible() {
    let seed: Vec<u8> = (0..=255).collect();
    let other = vec![7u8; 100];
    let run = |state| {
        let mut rng = Rng(state);
        (0..50).map(|_| mutate(&seed, &other, &mut rng)).collect::<Vec<_>>()
    };
    let a = run(1);
    assert_eq!(a, run(1));
    assert!(a.iter().filter(|m| **m != seed).count() >= 45, "most mutations must change the input");
}
