//! Writes the fuzz targets' seeds (`rayemb_dev::fuzz::seeds`) to `fuzz/corpus/TARGET/`:
//! `cargo run -p rayemb-dev --example fuzz_seeds` (scripts/fuzz-seeds runs it).

fn main() -> Result<(), rayemb_dev::DevError> {
    let corpus = rayemb_dev::repo_root().join("fuzz/corpus");
    let seeds = rayemb_dev::fuzz::seeds()?;
    for seed in &seeds {
        let dir = corpus.join(seed.target);
        std::fs::create_dir_all(&dir)?;
        std::fs::write(dir.join(&seed.name), &seed.bytes)?;
    }
    println!("fuzz_seeds: {} seeds in {}", seeds.len(), corpus.display());
    Ok(())
}
