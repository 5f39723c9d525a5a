//! The student's linear companion: a bag-of-features linear model over the named features of
//! [`crate::features::wide`], trained apart from the transformer and added to its logits with a
//! weight fitted on dev (`config.json` `wide`). In a model directory: `wide.json` (the feature
//! names, in row order) and `wide.safetensors` (`weight` `[features, 4]`, `bias` `[4]`).
//!
//! Two models trained apart make different mistakes, and the sum of their logits corrects part
//! of each one's: the linear model reads every word pair and the robot's words around the
//! interruption point with nothing to share between them, the transformer reads them in context.

use super::ModelError;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;

/// The format name in `wide.json`.
pub const FORMAT: &str = "bargein-wide";

/// `config.json` `wide`: how the linear model joins the transformer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WideConfig {
    /// The feature recipe ([`crate::features::wide::RECIPE`]).
    pub recipe: String,
    /// Logits are the transformer's plus `weight` times the linear model's (before temperature).
    pub weight: f64,
    /// Number of features (rows of the table).
    pub features: usize,
}

/// The linear model's contents: `wide.json` has all but `bias` and `weights`, which are in
/// `wide.safetensors`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WideFile {
    pub format: String,
    pub recipe: String,
    pub labels: Vec<String>,
    pub features: Vec<String>,
    #[serde(skip)]
    pub bias: [f32; 4],
    #[serde(skip)]
    pub weights: Vec<[f32; 4]>,
}

/// The file names in a model directory.
pub const NAMES: &str = "wide.json";
pub const WEIGHTS: &str = "wide.safetensors";

/// The linear model, ready for lookups.
#[derive(Debug, Clone, PartialEq)]
pub struct WideModel {
    pub file: WideFile,
    index: HashMap<String, u32>,
}

impl WideModel {
    /// From its parts; `features` and `weights` must have the same length and no feature twice.
    pub fn new(file: WideFile) -> Result<WideModel, String> {
        if file.features.len() != file.weights.len() {
            return Err(format!("{} features but {} rows of weights", file.features.len(), file.weights.len()));
        }
        if file.format != FORMAT {
            return Err(format!("format {:?}, expected {FORMAT:?}", file.format));
        }
        if let Some(v) = file.weights.iter().flatten().chain(&file.bias).find(|v| !v.is_finite()) {
            return Err(format!("a weight is not finite ({v})"));
        }
        let mut index = HashMap::with_capacity(file.features.len());
        for (i, f) in file.features.iter().enumerate() {
            if index.insert(f.clone(), i as u32).is_some() {
                return Err(format!("feature {f:?} appears twice"));
            }
        }
        Ok(WideModel { file, index })
    }

    /// Reads `wide.json` and `wide.safetensors` of the model directory `dir` and checks them
    /// against the model's `config.json` entry.
    pub fn load(dir: &Path, cfg: &WideConfig) -> Result<WideModel, ModelError> {
        let path = dir.join(NAMES);
        let wpath = dir.join(WEIGHTS);
        let invalid = |reason: String| ModelError::Invalid { path: path.clone(), reason };
        for p in [&path, &wpath] {
            if !p.is_file() {
                return Err(ModelError::Missing { path: p.clone() });
            }
        }
        let text = std::fs::read_to_string(&path).map_err(|e| invalid(e.to_string()))?;
        let mut file: WideFile = serde_json::from_str(&text).map_err(|e| invalid(e.to_string()))?;
        if file.recipe != cfg.recipe {
            return Err(invalid(format!("recipe {:?}, config.json says {:?}", file.recipe, cfg.recipe)));
        }
        if file.features.len() != cfg.features {
            return Err(invalid(format!("{} features, config.json says {}", file.features.len(), cfg.features)));
        }
        let labels: Vec<String> = crate::classify::Intent::ALL.iter().map(|i| i.as_str().to_string()).collect();
        if file.labels != labels {
            return Err(invalid("labels must be the four intents in order".into()));
        }
        let winvalid = |reason: String| ModelError::Invalid { path: wpath.clone(), reason };
        let tensors =
            candle_core::safetensors::load(&wpath, &candle_core::Device::Cpu).map_err(|e| winvalid(e.to_string()))?;
        let get = |name: &str, dims: &[usize]| -> Result<Vec<f32>, ModelError> {
            let t = tensors.get(name).ok_or_else(|| winvalid(format!("no tensor `{name}`")))?;
            if t.dims() != dims {
                return Err(winvalid(format!("`{name}` has shape {:?}, expected {dims:?}", t.dims())));
            }
            t.flatten_all()
                .and_then(|t| t.to_dtype(candle_core::DType::F32)?.to_vec1())
                .map_err(|e| winvalid(e.to_string()))
        };
        let bias = get("bias", &[4])?;
        file.bias = [bias[0], bias[1], bias[2], bias[3]];
        file.weights = get("weight", &[file.features.len(), 4])?.chunks(4).map(|r| [r[0], r[1], r[2], r[3]]).collect();
        WideModel::new(file).map_err(invalid)
    }

    /// Writes `wide.safetensors` and `wide.json` into `dir`, each atomically.
    pub fn save(&self, dir: &Path) -> Result<(), crate::data::DataError> {
        let io =
            |path: std::path::PathBuf, e: String| crate::data::DataError::Io { path, source: std::io::Error::other(e) };
        let n = self.file.features.len();
        let flat: Vec<f32> = self.file.weights.iter().flatten().copied().collect();
        let dev = candle_core::Device::Cpu;
        let tensors: HashMap<String, candle_core::Tensor> = [
            ("weight".to_string(), candle_core::Tensor::from_vec(flat, (n, 4), &dev)),
            ("bias".to_string(), candle_core::Tensor::from_vec(self.file.bias.to_vec(), 4, &dev)),
        ]
        .into_iter()
        .map(|(k, t)| t.map(|t| (k, t)))
        .collect::<candle_core::Result<_>>()
        .map_err(|e| io(dir.join(WEIGHTS), e.to_string()))?;
        let tmp = dir.join(format!(".{WEIGHTS}.tmp"));
        candle_core::safetensors::save(&tensors, &tmp).map_err(|e| io(tmp.clone(), e.to_string()))?;
        std::fs::rename(&tmp, dir.join(WEIGHTS)).map_err(|e| io(dir.join(WEIGHTS), e.to_string()))?;
        let text = serde_json::to_string(&self.file).expect("the linear model serialises");
        crate::data::atomic_write(dir.join(NAMES), text.as_bytes())
    }

    /// The rows of the features this model knows (others are left out), in feature order.
    pub fn rows(&self, features: &[String]) -> Vec<u32> {
        features.iter().filter_map(|f| self.index.get(f).copied()).collect()
    }

    /// The linear model's logits for these rows.
    pub fn logits(&self, rows: &[u32]) -> [f32; 4] {
        let mut out = self.file.bias;
        for &r in rows {
            let w = &self.file.weights[r as usize];
            for k in 0..4 {
                out[k] += w[k];
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn file() -> WideFile {
        WideFile {
            format: FORMAT.into(),
            recipe: crate::features::wide::RECIPE.into(),
            labels: crate::classify::Intent::ALL.iter().map(|i| i.as_str().to_string()).collect(),
            bias: [0.5, 0.0, 0.0, -0.5],
            features: vec!["u:yes".into(), "u:?".into()],
            weights: vec![[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 2.0, 0.25]],
        }
    }

    #[test]
    fn rows_and_logits() {
        let m = WideModel::new(file()).unwrap();
        let rows = m.rows(&["u:?".into(), "u:unknown".into(), "u:yes".into()]);
        assert_eq!(rows, vec![1, 0]);
        assert_eq!(m.logits(&rows), [1.5, 0.0, 2.0, -0.25]);
        assert_eq!(m.logits(&[]), [0.5, 0.0, 0.0, -0.5]);
    }

    #[test]
    fn bad_files_are_refused_naming_the_problem() {
        let mut f = file();
        f.features.push("u:yes".into());
        f.weights.push([0.0; 4]);
        assert!(WideModel::new(f).unwrap_err().contains("twice"));
        let mut f = file();
        f.weights.pop();
        assert!(WideModel::new(f).unwrap_err().contains("rows"));
        let mut f = file();
        f.bias[2] = f32::NAN;
        assert!(WideModel::new(f).unwrap_err().contains("finite"));
        let dir = std::env::temp_dir().join(format!("bargein-wide-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let m = WideModel::new(file()).unwrap();
        m.save(&dir).unwrap();
        let cfg = WideConfig { recipe: crate::features::wide::RECIPE.into(), weight: 1.0, features: 2 };
        assert_eq!(WideModel::load(&dir, &cfg).unwrap(), m);
        let wrong = WideConfig { features: 3, ..cfg.clone() };
        let e = WideModel::load(&dir, &wrong).unwrap_err().to_string();
        assert!(e.contains("wide.json") && e.contains("config.json says 3"), "{e}");
        // a table of the wrong shape
        let mut other = file();
        other.features.push("u:no".into());
        other.weights.push([0.0; 4]);
        let names = std::fs::read(dir.join(NAMES)).unwrap();
        WideModel::new(other).unwrap().save(&dir).unwrap();
        std::fs::write(dir.join(NAMES), &names).unwrap();
        let e = WideModel::load(&dir, &cfg).unwrap_err().to_string();
        assert!(e.contains("wide.safetensors") && e.contains("[3, 4]"), "{e}");
        std::fs::write(dir.join(NAMES), "{\"format\": ").unwrap();
        let e = WideModel::load(&dir, &cfg).unwrap_err().to_string();
        assert!(e.contains("wide.json") && e.contains("EOF"), "{e}");
        std::fs::remove_file(dir.join(WEIGHTS)).unwrap();
        let e = WideModel::load(&dir, &cfg).unwrap_err();
        assert!(matches!(&e, ModelError::Missing { path } if path.ends_with(WEIGHTS)), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
