//! Checkpoints: the weights plus the optimiser's state and the step, so that a run can span
//! several sittings.

use std::path::{Path, PathBuf};

use candle_core::Device;

use super::Trainer;
use crate::error::EmbedError;
use crate::scene::TrainingScene;
use crate::training::TrainConfig;
use crate::weights::{EXTRA_PREFIX, Weights};

impl Trainer {
    /// Writes a checkpoint: the weights plus the optimiser state and the step, so that
    /// [`resume`](Self::resume) continues the same run.
    ///
    /// See [`Trainer`] for an example.
    pub fn save_checkpoint(&self, path: &Path) -> Result<(), EmbedError> {
        let mut w = self.weights("checkpoint");
        if let serde_json::Value::Object(ref mut t) = w.training {
            t.insert("optimizer".into(), serde_json::json!({"step": self.step, "adam_t": self.adam.t}));
        }
        let mut extra = Vec::with_capacity(2 * self.names.len());
        for (n, (m, v)) in self.names.iter().zip(self.adam.m.iter().zip(&self.adam.v)) {
            extra.push((format!("{EXTRA_PREFIX}m.{n}"), m.clone()));
            extra.push((format!("{EXTRA_PREFIX}v.{n}"), v.clone()));
        }
        w.save_with(path, &extra)
    }

    /// Continues a run from a checkpoint written by [`save_checkpoint`](Self::save_checkpoint).
    ///
    /// See [`Trainer`] for an example.
    pub fn resume(
        path: &Path,
        config: TrainConfig,
        scenes: impl IntoIterator<Item = TrainingScene>,
    ) -> Result<Self, EmbedError> {
        let (w, extra) = Weights::load_with_extra(path, &Device::Cpu)?;
        let bad = |r: String| EmbedError::Weights { path: PathBuf::from(path), reason: r };
        let opt =
            w.training.get("optimizer").cloned().ok_or_else(|| bad("not a checkpoint: no optimizer state".into()))?;
        let mut t = Self::with_encoder(w.encoder, config, scenes)?;
        t.step = opt.get("step").and_then(|v| v.as_u64()).ok_or_else(|| bad("checkpoint has no step".into()))? as usize;
        t.adam.t =
            opt.get("adam_t").and_then(|v| v.as_u64()).ok_or_else(|| bad("checkpoint has no adam_t".into()))? as usize;
        for (i, name) in t.names.iter().enumerate() {
            for (which, store) in [("m", &mut t.adam.m), ("v", &mut t.adam.v)] {
                let key = format!("{EXTRA_PREFIX}{which}.{name}");
                let m = extra.get(&key).ok_or_else(|| bad(format!("missing {key}")))?;
                if m.dims() != t.vars[i].as_tensor().dims() {
                    return Err(bad(format!("{key} has shape {:?}", m.dims())));
                }
                store[i] = m.clone();
            }
        }
        Ok(t)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::encoder::EncoderConfig;

    fn tiny() -> (EncoderConfig, TrainConfig, TrainingScene) {
        let enc = EncoderConfig::default().with_input_size(32).with_widths([4, 8, 8, 8], 8).with_embedding_dim(8);
        let mut c = TrainConfig::default().with_steps(3).with_seed(2).with_optimiser(3e-3, 0.05);
        c.image_size = 32;
        c.queries_per_step = 1;
        c.points_per_query = 8;
        c.validate_every = 0;
        c.validation_views = 1;
        c.grid = rayemb_geom::TemplateGrid::default().with_steps(3, 3);
        let p = rayemb_drr::Phantom::builder().seed(1).dims([32, 32, 32]).build().unwrap_or_else(|e| panic!("{e}"));
        let scene = TrainingScene::new(&p.attenuation().unwrap_or_else(|e| panic!("{e}")), &p.bone_mask(), 500, 0)
            .unwrap_or_else(|e| panic!("{e}"));
        (enc, c, scene)
    }

    #[test]
    fn a_checkpoint_keeps_the_step_and_the_moments_and_plain_weights_are_refused() {
        let (enc, c, scene) = tiny();
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let path = dir.path().join("c.safetensors");
        let mut t = Trainer::new(enc, c.clone(), [scene.clone()]).unwrap_or_else(|e| panic!("{e}"));
        t.run(None, |_| {}).unwrap_or_else(|e| panic!("{e}"));
        t.save_checkpoint(&path).unwrap_or_else(|e| panic!("{e}"));
        let back = Trainer::resume(&path, c.clone(), [scene.clone()]).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!((back.step, back.adam.t), (3, 3));
        for (a, b) in t.adam.v.iter().zip(&back.adam.v) {
            let (a, b) =
                (a.flatten_all().and_then(|x| x.to_vec1::<f32>()), b.flatten_all().and_then(|x| x.to_vec1::<f32>()));
            assert_eq!(a.unwrap_or_else(|e| panic!("{e}")), b.unwrap_or_else(|e| panic!("{e}")));
        }
        let plain = dir.path().join("w.safetensors");
        t.weights("test").save(&plain).unwrap_or_else(|e| panic!("{e}"));
        let err = Trainer::resume(&plain, c, [scene]).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(err.contains("not a checkpoint"), "{err}");
    }
}
