//! DETR-style transformer layers (Carion et al. 2020) shared by VIRT and ACT: post-norm,
//! ReLU FFN, positional embeddings added to queries and keys at every layer.

use burn::nn::attention::{MhaInput, MultiHeadAttention, MultiHeadAttentionConfig};
use burn::nn::{Dropout, DropoutConfig, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::relu;

/// Width and depth of a transformer layer.
#[derive(Config, Debug, PartialEq)]
pub struct TransformerLayerConfig {
    /// Token width.
    pub d_model: usize,
    /// Attention heads.
    pub n_heads: usize,
    /// FFN hidden width.
    pub d_ffn: usize,
    /// Dropout on attention weights and residual branches.
    #[config(default = 0.1)]
    pub dropout: f64,
}

impl TransformerLayerConfig {
    fn mha(&self, device: &Device) -> MultiHeadAttention {
        MultiHeadAttentionConfig::new(self.d_model, self.n_heads)
            .with_dropout(self.dropout)
            .with_min_float(-1.0e9)
            .init(device)
    }

    fn norm(&self, device: &Device) -> LayerNorm {
        LayerNormConfig::new(self.d_model).with_epsilon(1e-5).init(device)
    }

    /// Builds a decoder layer (self-attention, cross-attention, FFN).
    pub fn init_decoder(&self, device: &Device) -> DecoderLayer {
        DecoderLayer {
            self_attn: self.mha(device),
            cross_attn: self.mha(device),
            linear1: LinearConfig::new(self.d_model, self.d_ffn).init(device),
            linear2: LinearConfig::new(self.d_ffn, self.d_model).init(device),
            norm1: self.norm(device),
            norm2: self.norm(device),
            norm3: self.norm(device),
            dropout: DropoutConfig::new(self.dropout).init(),
        }
    }

    /// Builds an encoder layer (self-attention, FFN).
    pub fn init_encoder(&self, device: &Device) -> EncoderLayer {
        EncoderLayer {
            self_attn: self.mha(device),
            linear1: LinearConfig::new(self.d_model, self.d_ffn).init(device),
            linear2: LinearConfig::new(self.d_ffn, self.d_model).init(device),
            norm1: self.norm(device),
            norm2: self.norm(device),
            dropout: DropoutConfig::new(self.dropout).init(),
        }
    }
}

/// DETR decoder layer.
#[derive(Module, Debug)]
pub struct DecoderLayer {
    /// Self-attention among the queries.
    pub self_attn: MultiHeadAttention,
    /// Cross-attention from queries to the memory tokens.
    pub cross_attn: MultiHeadAttention,
    /// FFN expansion.
    pub linear1: Linear,
    /// FFN projection.
    pub linear2: Linear,
    /// Norm after self-attention.
    pub norm1: LayerNorm,
    /// Norm after cross-attention.
    pub norm2: LayerNorm,
    /// Norm after the FFN.
    pub norm3: LayerNorm,
    /// Residual dropout.
    pub dropout: Dropout,
}

impl DecoderLayer {
    /// # Shapes
    /// - `tgt`, `query_pos`: `[batch, queries, d]`
    /// - `memory`, `memory_pos`: `[batch, tokens, d]`
    /// - `memory_pad`: `[batch, tokens]`, true where a token is padding
    /// - returns `[batch, queries, d]`, and the cross-attention weights of the queries over
    ///   the memory tokens, `[batch, heads, queries, tokens]`
    pub fn forward(
        &self,
        tgt: Tensor<3>,
        query_pos: Tensor<3>,
        memory: Tensor<3>,
        memory_pos: Tensor<3>,
        memory_pad: Option<Tensor<2, Bool>>,
    ) -> (Tensor<3>, Tensor<4>) {
        let q = tgt.clone() + query_pos.clone();
        let attn = self.self_attn.forward(MhaInput::new(q.clone(), q, tgt.clone())).context;
        let tgt = self.norm1.forward(tgt + self.dropout.forward(attn));
        let mut input = MhaInput::new(tgt.clone() + query_pos, memory.clone() + memory_pos, memory);
        if let Some(pad) = memory_pad {
            input = input.mask_pad(pad);
        }
        let cross = self.cross_attn.forward(input);
        let tgt = self.norm2.forward(tgt + self.dropout.forward(cross.context));
        let ffn =
            self.linear2.forward(self.dropout.forward(relu(self.linear1.forward(tgt.clone()))));
        (self.norm3.forward(tgt + self.dropout.forward(ffn)), cross.weights)
    }
}

/// The DETR decoder over `layers`: learned `queries` (`[queries, d]`, also their positions)
/// attend to the memory, starting from zeros; `each` sees every layer's output and its
/// cross-attention weights (`[batch, heads, queries, tokens]`), and the last layer's output is
/// returned.
///
/// # Shapes
/// - `memory`, `memory_pos`: `[batch, tokens, d]`; `memory_pad`: `[batch, tokens]`, true where
///   a token is padding; returns `[batch, queries, d]`
pub fn decode_queries(
    layers: &[DecoderLayer],
    queries: Tensor<2>,
    memory: Tensor<3>,
    memory_pos: Tensor<3>,
    memory_pad: Tensor<2, Bool>,
    mut each: impl FnMut(&Tensor<3>, Tensor<4>),
) -> Tensor<3> {
    let [b, _, d] = memory.dims();
    let t = queries.dims()[0];
    let query_pos = queries.unsqueeze_dim::<3>(0).expand([b, t, d]);
    let mut tgt = Tensor::<3>::zeros([b, t, d], &memory.device());
    for layer in layers {
        let weights;
        (tgt, weights) = layer.forward(
            tgt,
            query_pos.clone(),
            memory.clone(),
            memory_pos.clone(),
            Some(memory_pad.clone()),
        );
        each(&tgt, weights);
    }
    tgt
}

/// DETR encoder layer.
#[derive(Module, Debug)]
pub struct EncoderLayer {
    /// Self-attention.
    pub self_attn: MultiHeadAttention,
    /// FFN expansion.
    pub linear1: Linear,
    /// FFN projection.
    pub linear2: Linear,
    /// Norm after attention.
    pub norm1: LayerNorm,
    /// Norm after the FFN.
    pub norm2: LayerNorm,
    /// Residual dropout.
    pub dropout: Dropout,
}

impl EncoderLayer {
    /// # Shapes
    /// - `x`, `pos`: `[batch, tokens, d]`; `pad`: `[batch, tokens]` true = padding; returns `[batch, tokens, d]`.
    pub fn forward(&self, x: Tensor<3>, pos: Tensor<3>, pad: Option<Tensor<2, Bool>>) -> Tensor<3> {
        let q = x.clone() + pos;
        let mut input = MhaInput::new(q.clone(), q, x.clone());
        if let Some(pad) = pad {
            input = input.mask_pad(pad);
        }
        let attn = self.self_attn.forward(input).context;
        let x = self.norm1.forward(x + self.dropout.forward(attn));
        let ffn = self.linear2.forward(self.dropout.forward(relu(self.linear1.forward(x.clone()))));
        self.norm2.forward(x + self.dropout.forward(ffn))
    }
}
