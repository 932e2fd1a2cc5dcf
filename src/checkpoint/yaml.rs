//! Typed reads from the official hydra `config.yaml` and HF `config.json` files, with errors
//! naming the file and the missing field.

use crate::error::{Error, Result};
use std::path::{Path, PathBuf};
use yaml_rust2::Yaml;

/// A YAML (or JSON, which is YAML) document with its file name, for error messages.
pub struct Doc {
    pub path: PathBuf,
    pub root: Yaml,
}

impl Doc {
    pub fn load(path: &Path) -> Result<Doc> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::Io {
            path: path.into(),
            source: e,
        })?;
        let mut docs = yaml_rust2::YamlLoader::load_from_str(&text)
            .map_err(|e| Error::file(path, format!("not valid YAML/JSON: {e}")))?;
        if docs.is_empty() {
            return Err(Error::file(path, "empty file"));
        }
        Ok(Doc {
            path: path.into(),
            root: docs.swap_remove(0),
        })
    }

    pub fn node(&self, keys: &[&str]) -> &Yaml {
        let mut n = &self.root;
        for k in keys {
            n = &n[*k];
        }
        n
    }

    fn missing(&self, keys: &[&str], want: &str) -> Error {
        Error::file(
            &self.path,
            format!("`{}` is missing or not {want}", keys.join(".")),
        )
    }

    pub fn has(&self, keys: &[&str]) -> bool {
        !matches!(self.node(keys), Yaml::BadValue | Yaml::Null)
    }

    pub fn usize(&self, keys: &[&str]) -> Result<usize> {
        match self.node(keys) {
            Yaml::Integer(i) if *i >= 0 => Ok(*i as usize),
            _ => Err(self.missing(keys, "a non-negative integer")),
        }
    }

    pub fn usize_or(&self, keys: &[&str], default: usize) -> Result<usize> {
        if self.has(keys) {
            self.usize(keys)
        } else {
            Ok(default)
        }
    }

    /// Numbers, including `1e-12` which YAML 1.1 readers (PyYAML) keep as a string.
    pub fn f64(&self, keys: &[&str]) -> Result<f64> {
        match self.node(keys) {
            Yaml::Integer(i) => Ok(*i as f64),
            Yaml::Real(s) | Yaml::String(s) => {
                s.trim().parse().map_err(|_| self.missing(keys, "a number"))
            }
            _ => Err(self.missing(keys, "a number")),
        }
    }

    pub fn f64_or(&self, keys: &[&str], default: f64) -> Result<f64> {
        if self.has(keys) {
            self.f64(keys)
        } else {
            Ok(default)
        }
    }

    pub fn bool_or(&self, keys: &[&str], default: bool) -> Result<bool> {
        match self.node(keys) {
            Yaml::Boolean(b) => Ok(*b),
            Yaml::BadValue | Yaml::Null => Ok(default),
            _ => Err(self.missing(keys, "a boolean")),
        }
    }

    pub fn str(&self, keys: &[&str]) -> Result<String> {
        match self.node(keys) {
            Yaml::String(s) => Ok(s.clone()),
            _ => Err(self.missing(keys, "a string")),
        }
    }

    pub fn str_or(&self, keys: &[&str], default: &str) -> Result<String> {
        if self.has(keys) {
            self.str(keys)
        } else {
            Ok(default.to_string())
        }
    }

    pub fn f32x3(&self, keys: &[&str]) -> Result<[f32; 3]> {
        match self.node(keys) {
            Yaml::Array(a) if a.len() == 3 => {
                let mut out = [0f32; 3];
                for (o, v) in out.iter_mut().zip(a) {
                    *o = match v {
                        Yaml::Real(s) => s
                            .parse::<f64>()
                            .map_err(|_| self.missing(keys, "3 numbers"))?
                            as f32,
                        Yaml::Integer(i) => *i as f32,
                        _ => return Err(self.missing(keys, "3 numbers")),
                    };
                }
                Ok(out)
            }
            _ => Err(self.missing(keys, "a list of 3 numbers")),
        }
    }
}
