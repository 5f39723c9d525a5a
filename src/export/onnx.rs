//! The student as an ONNX graph (opset 17), written node by node from the checkpoint with
//! `onnx-protobuf`: the same computation as [`crate::classify::student::Student::forward`],
//! followed by the calibration temperature, so that `probs` equals what
//! [`crate::classify::StudentClassifier`] returns.
//!
//! Inputs (`B` batch, `L` lexical tokens, both dynamic; `L` at most `max_tokens`):
//! `input_ids` int64 `[B, L]`, `type_ids` int64 `[B, L]` (0 user, 1 said, 2 unsaid),
//! `lex_mask` float `[B, L]` (1 real token, 0 padding), `timing` float `[B, timing_dim]`,
//! `acoustic` float `[B, acoustic_tokens, acoustic_dim]` (zeros without audio),
//! `acoustic_mask` float `[B]` (1 when the acoustic tokens are present), and for a model with a
//! linear companion `wide_rows` int64 `[B, F]` (its rows of the example's features, padded with
//! the zero row after the last; `F` dynamic, at least 1).
//! Outputs: `logits` float `[B, labels]` (before temperature) and `probs` float `[B, labels]`
//! (softmax of logits / temperature).

use crate::classify::student::wide::WideModel;
use crate::classify::student::ModelConfig;
use candle_core::Tensor;
use onnx_protobuf::{
    attribute_proto::AttributeType, tensor_proto::DataType, tensor_shape_proto, type_proto, AttributeProto, GraphProto,
    Message, ModelProto, NodeProto, OperatorSetIdProto, StringStringEntryProto, TensorProto, TensorShapeProto,
    TypeProto, ValueInfoProto,
};
use std::collections::HashMap;

/// The opset the graph is written for (it has `LayerNormalization`).
pub const OPSET: i64 = 17;
/// ONNX IR version 8 (ONNX 1.12, the release that introduced opset 17).
pub const IR_VERSION: i64 = 8;

/// Names of the graph's inputs, in order.
pub const INPUTS: [&str; 6] = ["input_ids", "type_ids", "lex_mask", "timing", "acoustic", "acoustic_mask"];
/// Names of the graph's outputs, in order.
pub const OUTPUTS: [&str; 2] = ["logits", "probs"];

struct Builder<'a> {
    weights: &'a HashMap<String, Tensor>,
    graph: GraphProto,
    next: usize,
}

fn attr_int(name: &str, v: i64) -> AttributeProto {
    AttributeProto { name: name.into(), type_: AttributeType::INT.into(), i: v, ..Default::default() }
}

fn attr_ints(name: &str, v: &[i64]) -> AttributeProto {
    AttributeProto { name: name.into(), type_: AttributeType::INTS.into(), ints: v.to_vec(), ..Default::default() }
}

fn attr_float(name: &str, v: f32) -> AttributeProto {
    AttributeProto { name: name.into(), type_: AttributeType::FLOAT.into(), f: v, ..Default::default() }
}

fn value_info(name: &str, elem: DataType, dims: &[Result<i64, &str>]) -> ValueInfoProto {
    let dim = dims
        .iter()
        .map(|d| tensor_shape_proto::Dimension {
            value: Some(match d {
                Ok(n) => tensor_shape_proto::dimension::Value::DimValue(*n),
                Err(p) => tensor_shape_proto::dimension::Value::DimParam(p.to_string()),
            }),
            ..Default::default()
        })
        .collect();
    let tensor = type_proto::Tensor {
        elem_type: elem as i32,
        shape: Some(TensorShapeProto { dim, ..Default::default() }).into(),
        ..Default::default()
    };
    ValueInfoProto {
        name: name.into(),
        type_: Some(TypeProto { value: Some(type_proto::Value::TensorType(tensor)), ..Default::default() }).into(),
        ..Default::default()
    }
}

impl<'a> Builder<'a> {
    fn weight(&self, name: &str) -> candle_core::Result<(Vec<f32>, Vec<usize>)> {
        let t = self.weights.get(name).ok_or_else(|| candle_core::Error::Msg(format!("no tensor {name}")))?;
        let dims = t.dims().to_vec();
        Ok((t.flatten_all()?.to_dtype(candle_core::DType::F32)?.to_vec1::<f32>()?, dims))
    }

    fn fresh(&mut self, hint: &str) -> String {
        self.next += 1;
        format!("{hint}_{}", self.next)
    }

    fn init_f32(&mut self, name: &str, values: &[f32], dims: &[usize]) -> String {
        debug_assert_eq!(values.len(), dims.iter().product::<usize>());
        let raw: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.graph.initializer.push(TensorProto {
            name: name.into(),
            dims: dims.iter().map(|&d| d as i64).collect(),
            data_type: DataType::FLOAT as i32,
            raw_data: raw,
            ..Default::default()
        });
        name.to_string()
    }

    fn init_i64(&mut self, hint: &str, values: &[i64]) -> String {
        let name = self.fresh(hint);
        let raw: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.graph.initializer.push(TensorProto {
            name: name.clone(),
            dims: vec![values.len() as i64],
            data_type: DataType::INT64 as i32,
            raw_data: raw,
            ..Default::default()
        });
        name
    }

    fn scalar_f32(&mut self, hint: &str, v: f32) -> String {
        let name = self.fresh(hint);
        self.init_f32(&name, &[v], &[])
    }

    fn node(&mut self, op: &str, inputs: &[&str], attrs: Vec<AttributeProto>) -> String {
        let out = self.fresh(&op.to_lowercase());
        self.node_named(op, inputs, attrs, &out);
        out
    }

    fn node_named(&mut self, op: &str, inputs: &[&str], attrs: Vec<AttributeProto>, out: &str) {
        let name = format!("n{}_{op}", self.graph.node.len());
        self.graph.node.push(NodeProto {
            op_type: op.into(),
            name,
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![out.to_string()],
            attribute: attrs,
            ..Default::default()
        });
    }

    /// `x @ W^T + b` for the candle linear `name` (`[out, in]` weight).
    fn linear(&mut self, x: &str, name: &str) -> candle_core::Result<String> {
        let (w, dims) = self.weight(&format!("{name}.weight"))?;
        let (b, _) = self.weight(&format!("{name}.bias"))?;
        let (out, inp) = (dims[0], dims[1]);
        let mut wt = vec![0f32; inp * out];
        for o in 0..out {
            for i in 0..inp {
                wt[i * out + o] = w[o * inp + i];
            }
        }
        let wn = self.init_f32(&format!("{name}.weight_t"), &wt, &[inp, out]);
        let bn = self.init_f32(&format!("{name}.bias"), &b, &[out]);
        let m = self.node("MatMul", &[x, &wn], vec![]);
        Ok(self.node("Add", &[&m, &bn], vec![]))
    }

    fn layer_norm(&mut self, x: &str, name: &str, eps: f32) -> candle_core::Result<String> {
        let (w, dims) = self.weight(&format!("{name}.weight"))?;
        let (b, _) = self.weight(&format!("{name}.bias"))?;
        let wn = self.init_f32(&format!("{name}.weight"), &w, &dims);
        let bn = self.init_f32(&format!("{name}.bias"), &b, &dims);
        Ok(self.node("LayerNormalization", &[x, &wn, &bn], vec![attr_int("axis", -1), attr_float("epsilon", eps)]))
    }

    /// Exact (erf) GELU, as candle's `gelu_erf`: `0.5 x (1 + erf(x / sqrt 2))`.
    fn gelu(&mut self, x: &str) -> String {
        let inv_sqrt2 = self.scalar_f32("inv_sqrt2", std::f32::consts::FRAC_1_SQRT_2);
        let half = self.scalar_f32("half", 0.5);
        let one = self.scalar_f32("one", 1.0);
        let s = self.node("Mul", &[x, &inv_sqrt2], vec![]);
        let e = self.node("Erf", &[&s], vec![]);
        let p = self.node("Add", &[&e, &one], vec![]);
        let xp = self.node("Mul", &[x, &p], vec![]);
        self.node("Mul", &[&xp, &half], vec![])
    }
}

/// Builds the ONNX model of a student checkpoint. `metadata` goes into the model's
/// `metadata_props` (key -> value).
pub fn student_to_onnx(
    weights: &HashMap<String, Tensor>,
    cfg: &ModelConfig,
    temperature: f64,
    wide: Option<(&WideModel, f64)>,
    metadata: &[(String, String)],
) -> candle_core::Result<ModelProto> {
    let mut b =
        Builder { weights, graph: GraphProto { name: "bargein_student".into(), ..Default::default() }, next: 0 };
    let d = cfg.hidden;
    let heads = cfg.heads;
    if heads == 0 || d % heads != 0 {
        return Err(candle_core::Error::Msg(format!("hidden {d} is not a multiple of heads {heads}")));
    }
    let hd = d / heads;
    let eps = cfg.layer_norm_eps as f32;
    let a = cfg.acoustic_tokens;

    // embeddings
    let (tok, tok_dims) = b.weight("embeddings.tokens.weight")?;
    let tok_w = b.init_f32("embeddings.tokens.weight", &tok, &tok_dims);
    let (pos, pos_dims) = b.weight("embeddings.positions.weight")?;
    let pos_w = b.init_f32("embeddings.positions.weight", &pos, &pos_dims);
    let (types, type_dims) = b.weight("embeddings.types.weight")?;
    if type_dims != [cfg.type_vocab(), d] {
        return Err(candle_core::Error::Msg("embeddings.types.weight: shape does not match the config".into()));
    }
    let types_w = b.init_f32("embeddings.types.weight", &types, &type_dims);
    let t_ids = b.node("Gather", &[&tok_w, "input_ids"], vec![attr_int("axis", 0)]);
    let ty = b.node("Gather", &[&types_w, "type_ids"], vec![attr_int("axis", 0)]);
    let len = b.node("Shape", &["input_ids"], vec![attr_int("start", 1), attr_int("end", 2)]);
    let zero = b.init_i64("zero", &[0]);
    let pe = b.node("Slice", &[&pos_w, &zero, &len, &zero], vec![]); // [L, d]
    let lex = b.node("Add", &[&t_ids, &pe], vec![]);
    let lex = b.node("Add", &[&lex, &ty], vec![]); // [B, L, d]
                                                   // timing token: linear + type embedding 3
    let timing = b.linear("timing", "embeddings.timing")?;
    let t_type = b.init_f32("type_timing", &types[3 * d..4 * d], &[d]);
    let timing = b.node("Add", &[&timing, &t_type], vec![]);
    let axis1 = b.init_i64("axis1", &[1]);
    let timing = b.node("Unsqueeze", &[&timing, &axis1], vec![]); // [B, 1, d]
                                                                  // acoustic tokens: linear + type embeddings 4..4+A
    let ac = b.linear("acoustic", "embeddings.acoustic")?; // [B, A, d]
    let a_type = b.init_f32("type_acoustic", &types[4 * d..(4 + a) * d], &[a, d]);
    let ac = b.node("Add", &[&ac, &a_type], vec![]);
    let x = b.node("Concat", &[&lex, &timing, &ac], vec![attr_int("axis", 1)]);
    let mut x = b.layer_norm(&x, "embeddings.norm", eps)?;

    // attention mask [B, S]: lexical mask, 1 for the timing token, the acoustic mask repeated
    let am = b.node("Unsqueeze", &["acoustic_mask", &axis1], vec![]); // [B, 1]
    let zero_f = b.scalar_f32("zero_f", 0.0);
    let one_f = b.scalar_f32("one_f", 1.0);
    let ones = b.node("Mul", &[&am, &zero_f], vec![]);
    let ones = b.node("Add", &[&ones, &one_f], vec![]);
    let reps = b.init_i64("repeats", &[1, a as i64]);
    let am = b.node("Tile", &[&am, &reps], vec![]); // [B, A]
    let mask = b.node("Concat", &["lex_mask", &ones, &am], vec![attr_int("axis", 1)]);
    let big = b.scalar_f32("big", 1e9);
    let mb = b.node("Sub", &[&mask, &one_f], vec![]);
    let mb = b.node("Mul", &[&mb, &big], vec![]);
    let axes12 = b.init_i64("axes12", &[1, 2]);
    let bias = b.node("Unsqueeze", &[&mb, &axes12], vec![]); // [B, 1, 1, S]

    let qkv_shape = b.init_i64("qkv_shape", &[0, 0, 3, heads as i64, hd as i64]);
    let ctx_shape = b.init_i64("ctx_shape", &[0, 0, d as i64]);
    let idx = [b.init_i64("i0", &[0]), b.init_i64("i1", &[1]), b.init_i64("i2", &[2])];
    let scale = b.scalar_f32("scale", (1.0 / (hd as f64).sqrt()) as f32);
    for i in 0..cfg.layers {
        let p = format!("layers.{i}");
        let n = b.layer_norm(&x, &format!("{p}.attn_norm"), eps)?;
        let qkv = b.linear(&n, &format!("{p}.attn.qkv"))?;
        let qkv = b.node("Reshape", &[&qkv, &qkv_shape], vec![]);
        let qkv = b.node("Transpose", &[&qkv], vec![attr_ints("perm", &[2, 0, 3, 1, 4])]); // [3, B, H, S, hd]
        let mut parts = Vec::new();
        for ix in &idx {
            let g = b.node("Gather", &[&qkv, ix], vec![attr_int("axis", 0)]); // [1, B, H, S, hd]
            parts.push(b.node("Squeeze", &[&g, &zero], vec![]));
        }
        let q = b.node("Mul", &[&parts[0], &scale], vec![]);
        let kt = b.node("Transpose", &[&parts[1]], vec![attr_ints("perm", &[0, 1, 3, 2])]);
        let scores = b.node("MatMul", &[&q, &kt], vec![]);
        let scores = b.node("Add", &[&scores, &bias], vec![]);
        let probs = b.node("Softmax", &[&scores], vec![attr_int("axis", -1)]);
        let ctx = b.node("MatMul", &[&probs, &parts[2]], vec![]); // [B, H, S, hd]
        let ctx = b.node("Transpose", &[&ctx], vec![attr_ints("perm", &[0, 2, 1, 3])]);
        let ctx = b.node("Reshape", &[&ctx, &ctx_shape], vec![]);
        let att = b.linear(&ctx, &format!("{p}.attn.out"))?;
        let h = b.node("Add", &[&x, &att], vec![]);
        let n = b.layer_norm(&h, &format!("{p}.ffn_norm"), eps)?;
        let up = b.linear(&n, &format!("{p}.ffn.up"))?;
        let g = b.gelu(&up);
        let down = b.linear(&g, &format!("{p}.ffn.down"))?;
        x = b.node("Add", &[&h, &down], vec![]);
    }
    // masked mean of the final states
    let x = b.layer_norm(&x, "final_norm", eps)?;
    let axis2 = b.init_i64("axis2", &[2]);
    let m = b.node("Unsqueeze", &[&mask, &axis2], vec![]); // [B, S, 1]
    let xm = b.node("Mul", &[&x, &m], vec![]);
    let num = b.node("ReduceSum", &[&xm, &axis1], vec![attr_int("keepdims", 0)]); // [B, d]
    let den = b.node("ReduceSum", &[&m, &axis1], vec![attr_int("keepdims", 0)]); // [B, 1]
    let pooled = b.node("Div", &[&num, &den], vec![]);
    let mut logits = b.linear(&pooled, "classifier")?;
    if cfg.lexical_head {
        // bag of lexical tokens: row type * vocab + id of lexical_head.weight, summed over real tokens
        let (w, dims) = b.weight("lexical_head.weight")?;
        if dims != [3 * cfg.vocab_size, cfg.labels] {
            return Err(candle_core::Error::Msg("lexical_head.weight: shape does not match the config".into()));
        }
        let head = b.init_f32("lexical_head.weight", &w, &dims);
        let vocab = b.init_i64("vocab_size", &[cfg.vocab_size as i64]);
        let off = b.node("Mul", &["type_ids", &vocab], vec![]);
        let rows = b.node("Add", &[&off, "input_ids"], vec![]);
        let bag = b.node("Gather", &[&head, &rows], vec![attr_int("axis", 0)]); // [B, L, labels]
        let lm = b.node("Unsqueeze", &["lex_mask", &axis2], vec![]); // [B, L, 1]
        let bag = b.node("Mul", &[&bag, &lm], vec![]);
        let bag = b.node("ReduceSum", &[&bag, &axis1], vec![attr_int("keepdims", 0)]); // [B, labels]
        logits = b.node("Add", &[&logits, &bag], vec![]);
    }
    if let Some((w, weight)) = wide {
        // the linear companion: its rows (weight times, and a last row of zeros for padding)
        // gathered for the example's features and summed, plus weight times its bias
        let weight = weight as f32;
        let mut table: Vec<f32> = w.file.weights.iter().flat_map(|r| r.map(|v| v * weight)).collect();
        table.extend([0.0; 4]);
        let table = b.init_f32("wide.weight", &table, &[w.file.features.len() + 1, cfg.labels]);
        let bias = b.init_f32("wide.bias", &w.file.bias.map(|v| v * weight), &[cfg.labels]);
        let rows = b.node("Gather", &[&table, "wide_rows"], vec![attr_int("axis", 0)]); // [B, F, labels]
        let sum = b.node("ReduceSum", &[&rows, &axis1], vec![attr_int("keepdims", 0)]); // [B, labels]
        let sum = b.node("Add", &[&sum, &bias], vec![]);
        logits = b.node("Add", &[&logits, &sum], vec![]);
    }
    b.node_named("Identity", &[&logits], vec![], "logits");
    let t = b.scalar_f32("temperature", temperature as f32);
    let scaled = b.node("Div", &[&logits, &t], vec![]);
    b.node_named("Softmax", &[&scaled], vec![attr_int("axis", -1)], "probs");

    let (bd, ld) = (Err("batch"), Err("tokens"));
    b.graph.input = vec![
        value_info("input_ids", DataType::INT64, &[bd, ld]),
        value_info("type_ids", DataType::INT64, &[bd, ld]),
        value_info("lex_mask", DataType::FLOAT, &[bd, ld]),
        value_info("timing", DataType::FLOAT, &[bd, Ok(cfg.timing_dim as i64)]),
        value_info("acoustic", DataType::FLOAT, &[bd, Ok(a as i64), Ok(cfg.acoustic_dim as i64)]),
        value_info("acoustic_mask", DataType::FLOAT, &[bd]),
    ];
    if wide.is_some() {
        b.graph.input.push(value_info("wide_rows", DataType::INT64, &[bd, Err("wide_features")]));
    }
    b.graph.output = vec![
        value_info("logits", DataType::FLOAT, &[bd, Ok(cfg.labels as i64)]),
        value_info("probs", DataType::FLOAT, &[bd, Ok(cfg.labels as i64)]),
    ];
    Ok(ModelProto {
        ir_version: IR_VERSION,
        opset_import: vec![OperatorSetIdProto { domain: String::new(), version: OPSET, ..Default::default() }],
        producer_name: "bargein".into(),
        producer_version: env!("CARGO_PKG_VERSION").into(),
        doc_string: "bargein student: interruption intent classifier (calibrated probabilities in `probs`)".into(),
        graph: Some(b.graph).into(),
        metadata_props: metadata
            .iter()
            .map(|(k, v)| StringStringEntryProto { key: k.clone(), value: v.clone(), ..Default::default() })
            .collect(),
        ..Default::default()
    })
}

/// The serialized bytes of a model.
pub fn to_bytes(model: &ModelProto) -> Result<Vec<u8>, String> {
    model.write_to_bytes().map_err(|e| e.to_string())
}
