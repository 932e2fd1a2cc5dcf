//! nn blocks built from the kernels: Linear, LayerNorm, the HF ViT layer, GPT-2 and T5 blocks.
//! Each block's fields mirror the checkpoint's module names.

pub mod vit;

use crate::checkpoint::{HostTensor, TensorMap};
use crate::error::{Error, Result};
use crate::gpu::{Gpu, Graph, Tensor};
use crate::ops::matmul::{self, Act, Epilogue, PackedWeight, WeightLayout};
use crate::ops::norm;

/// Host weights of one model, taken by name as the blocks load.
pub struct Weights {
    map: TensorMap,
    /// Pack matmul weights as f16 (f32 accumulation).
    pub f16: bool,
}

impl Weights {
    pub fn new(map: TensorMap) -> Self {
        Weights { map, f16: false }
    }

    /// Weights of a converted folder: f16 matmul weights when the folder stores f16, the adapter
    /// has SHADER_F16 and was not opened with `f32_weights`; f32 otherwise.
    pub fn for_model(map: TensorMap, conv: &crate::config::Converted, gpu: &Gpu) -> Self {
        Weights {
            map,
            f16: conv.dtype == "f16" && gpu.caps.f16 && !gpu.f32_weights,
        }
    }
    pub fn get(&self, name: &str) -> Result<&HostTensor> {
        self.map
            .get(name)
            .ok_or_else(|| Error::input(format!("weight `{name}` is missing")))
    }
    pub fn f32(&self, name: &str) -> Result<Vec<f32>> {
        self.get(name)?.to_f32()
    }
    /// Uploads a tensor as is.
    pub fn upload(&self, gpu: &Gpu, name: &str) -> Result<Tensor> {
        let t = self.get(name)?;
        gpu.upload_f32(name, &t.to_f32()?, &t.shape)
    }
}

/// `nn.Linear` (or HF `Conv1D`, by layout), packed for the matmul kernels.
pub struct Linear {
    pub w: PackedWeight,
}

impl Linear {
    /// Loads `{prefix}.weight` (and `{prefix}.bias` when present).
    pub fn load(gpu: &Gpu, w: &Weights, prefix: &str, layout: WeightLayout) -> Result<Self> {
        let wt = w.get(&format!("{prefix}.weight"))?;
        let flat: usize = wt.shape[1..].iter().product();
        let (k, n) = match layout {
            WeightLayout::OutIn => (flat, wt.shape[0]),
            WeightLayout::InOut => (wt.shape[0], flat),
        };
        let bias_name = format!("{prefix}.bias");
        let bias = if w.map.contains_key(&bias_name) {
            Some(w.f32(&bias_name)?)
        } else {
            None
        };
        Ok(Linear {
            w: PackedWeight::new_as(
                gpu,
                &format!("{prefix}.weight"),
                &wt.to_f32()?,
                k,
                n,
                layout,
                bias.as_deref(),
                w.f16,
            )?,
        })
    }

    /// Several PyTorch Linears with the same input, fused into one (outputs concatenated);
    /// biases when all have them (T5's have none).
    pub fn load_fused(gpu: &Gpu, w: &Weights, prefixes: &[String]) -> Result<Self> {
        let mut wcat = Vec::new();
        let mut bcat = Vec::new();
        let mut k = 0;
        let mut n = 0;
        let with_bias = prefixes
            .iter()
            .all(|p| w.map.contains_key(&format!("{p}.bias")));
        for p in prefixes {
            let wt = w.get(&format!("{p}.weight"))?;
            k = wt.shape[1];
            n += wt.shape[0];
            wcat.extend(wt.to_f32()?);
            if with_bias {
                bcat.extend(w.f32(&format!("{p}.bias"))?);
            }
        }
        let bias = with_bias.then_some(&bcat[..]);
        Ok(Linear {
            w: PackedWeight::new_as(
                gpu,
                &prefixes.join("+"),
                &wcat,
                k,
                n,
                WeightLayout::OutIn,
                bias,
                w.f16,
            )?,
        })
    }

    pub fn forward(
        &self,
        g: &mut Graph,
        x: &Tensor,
        act: Option<Act>,
        residual: Option<&Tensor>,
    ) -> Result<Tensor> {
        matmul::matmul(g, x, &self.w, Epilogue { act, residual })
    }
}

/// LayerNorm (β present) or RMSNorm (T5, no β).
pub struct Norm {
    pub weight: Tensor,
    pub bias: Option<Tensor>,
    pub eps: f32,
}

impl Norm {
    pub fn layer_norm(gpu: &Gpu, w: &Weights, prefix: &str, eps: f64) -> Result<Self> {
        Ok(Norm {
            weight: w.upload(gpu, &format!("{prefix}.weight"))?,
            bias: Some(w.upload(gpu, &format!("{prefix}.bias"))?),
            eps: eps as f32,
        })
    }
    pub fn rms_norm(gpu: &Gpu, w: &Weights, prefix: &str, eps: f64) -> Result<Self> {
        Ok(Norm {
            weight: w.upload(gpu, &format!("{prefix}.weight"))?,
            bias: None,
            eps: eps as f32,
        })
    }
    pub fn forward(&self, g: &mut Graph, x: &Tensor) -> Result<Tensor> {
        match &self.bias {
            Some(b) => norm::layer_norm(g, x, &self.weight, b, self.eps),
            None => norm::rms_norm(g, x, &self.weight, self.eps),
        }
    }
}

/// The activation a config names.
pub fn act_of(name: &str) -> Result<Act> {
    Ok(match name {
        "gelu" => Act::Gelu,
        "gelu_new" | "gelu_pytorch_tanh" => Act::GeluTanh,
        "relu" => Act::Relu,
        "tanh" => Act::Tanh,
        other => {
            return Err(Error::input(format!(
                "activation `{other}` is not supported"
            )))
        }
    })
}
