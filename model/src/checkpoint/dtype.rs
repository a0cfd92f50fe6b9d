//! Element types of stored tensors and arrays, and their conversion to f32.

use std::fmt;

/// The element type of a tensor or array as it was stored (before any
/// conversion to f32).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum DType {
    /// IEEE half precision.
    F16,
    /// bfloat16.
    BF16,
    /// IEEE single precision.
    F32,
    /// IEEE double precision.
    F64,
    /// Signed 8-bit integer.
    I8,
    /// Signed 16-bit integer.
    I16,
    /// Signed 32-bit integer.
    I32,
    /// Signed 64-bit integer.
    I64,
    /// Unsigned 8-bit integer.
    U8,
    /// Unsigned 16-bit integer.
    U16,
    /// Unsigned 32-bit integer.
    U32,
    /// Unsigned 64-bit integer.
    U64,
    /// Boolean, one byte per element (0 or 1).
    Bool,
}

impl DType {
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            DType::I8 | DType::U8 | DType::Bool => 1,
            DType::F16 | DType::BF16 | DType::I16 | DType::U16 => 2,
            DType::F32 | DType::I32 | DType::U32 => 4,
            DType::F64 | DType::I64 | DType::U64 => 8,
        }
    }

    /// Short lowercase name as numpy / torch spell it (`float32`, `int64`, `bool`, ...).
    pub fn name(self) -> &'static str {
        match self {
            DType::F16 => "float16",
            DType::BF16 => "bfloat16",
            DType::F32 => "float32",
            DType::F64 => "float64",
            DType::I8 => "int8",
            DType::I16 => "int16",
            DType::I32 => "int32",
            DType::I64 => "int64",
            DType::U8 => "uint8",
            DType::U16 => "uint16",
            DType::U32 => "uint32",
            DType::U64 => "uint64",
            DType::Bool => "bool",
        }
    }

    /// True for the floating-point types.
    pub fn is_float(self) -> bool {
        matches!(self, DType::F16 | DType::BF16 | DType::F32 | DType::F64)
    }

    /// The dtype of a torch storage class name (`FloatStorage`, `LongStorage`,
    /// ...); `None` for unknown names. `UntypedStorage` maps to `U8` (bytes).
    pub fn from_torch_storage(name: &str) -> Option<DType> {
        Some(match name {
            "FloatStorage" => DType::F32,
            "DoubleStorage" => DType::F64,
            "HalfStorage" => DType::F16,
            "BFloat16Storage" => DType::BF16,
            "LongStorage" => DType::I64,
            "IntStorage" => DType::I32,
            "ShortStorage" => DType::I16,
            "CharStorage" => DType::I8,
            "ByteStorage" | "UntypedStorage" => DType::U8,
            "BoolStorage" => DType::Bool,
            _ => return None,
        })
    }

    /// The dtype of a `torch.<name>` dtype object (`float32`, `half`, `long`, ...).
    pub fn from_torch_dtype(name: &str) -> Option<DType> {
        Some(match name {
            "float32" | "float" => DType::F32,
            "float64" | "double" => DType::F64,
            "float16" | "half" => DType::F16,
            "bfloat16" => DType::BF16,
            "int64" | "long" => DType::I64,
            "int32" | "int" => DType::I32,
            "int16" | "short" => DType::I16,
            "int8" => DType::I8,
            "uint8" => DType::U8,
            "uint16" => DType::U16,
            "uint32" => DType::U32,
            "uint64" => DType::U64,
            "bool" => DType::Bool,
            _ => return None,
        })
    }

    /// The dtype of a numpy type code without byte-order prefix (`f4`, `u1`, `b1`, ...).
    pub fn from_numpy_code(code: &str) -> Option<DType> {
        Some(match code {
            "f2" | "e" => DType::F16,
            "f4" | "f" => DType::F32,
            "f8" | "d" => DType::F64,
            "i1" | "b" => DType::I8,
            "i2" | "h" => DType::I16,
            "i4" | "i" => DType::I32,
            "i8" | "q" | "l" => DType::I64,
            "u1" | "B" => DType::U8,
            "u2" | "H" => DType::U16,
            "u4" | "I" => DType::U32,
            "u8" | "Q" | "L" => DType::U64,
            "b1" | "?" => DType::Bool,
            _ => return None,
        })
    }

    /// Decodes one little-endian element (`bytes.len() == self.size()`) to f32.
    /// Integers convert with `as` (rounding to nearest for large magnitudes),
    /// bool to 0.0 / 1.0.
    pub fn le_to_f32(self, b: &[u8]) -> f32 {
        let mut a = [0u8; 8];
        a[..b.len().min(8)].copy_from_slice(&b[..b.len().min(8)]);
        match self {
            DType::F16 => half::f16::from_le_bytes([a[0], a[1]]).to_f32(),
            DType::BF16 => half::bf16::from_le_bytes([a[0], a[1]]).to_f32(),
            DType::F32 => f32::from_le_bytes([a[0], a[1], a[2], a[3]]),
            DType::F64 => f64::from_le_bytes(a) as f32,
            DType::I8 => a[0] as i8 as f32,
            DType::I16 => i16::from_le_bytes([a[0], a[1]]) as f32,
            DType::I32 => i32::from_le_bytes([a[0], a[1], a[2], a[3]]) as f32,
            DType::I64 => i64::from_le_bytes(a) as f32,
            DType::U8 => a[0] as f32,
            DType::U16 => u16::from_le_bytes([a[0], a[1]]) as f32,
            DType::U32 => u32::from_le_bytes([a[0], a[1], a[2], a[3]]) as f32,
            DType::U64 => u64::from_le_bytes(a) as f32,
            DType::Bool => {
                if a[0] != 0 {
                    1.0
                } else {
                    0.0
                }
            }
        }
    }

    /// Decodes a whole little-endian buffer (`len` a multiple of `size()`) to f32.
    pub fn le_slice_to_f32(self, bytes: &[u8]) -> Vec<f32> {
        match self {
            DType::F32 => bytes
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect(),
            _ => bytes
                .chunks_exact(self.size())
                .map(|b| self.le_to_f32(b))
                .collect(),
        }
    }
}

impl fmt::Display for DType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_and_decoding() {
        assert_eq!(DType::BF16.size(), 2);
        assert_eq!(DType::I64.size(), 8);
        assert_eq!(DType::I64.le_to_f32(&(-3i64).to_le_bytes()), -3.0);
        assert_eq!(
            DType::F16.le_to_f32(&half::f16::from_f32(0.5).to_le_bytes()),
            0.5
        );
        assert_eq!(DType::Bool.le_to_f32(&[2]), 1.0);
        assert_eq!(DType::from_torch_storage("LongStorage"), Some(DType::I64));
        assert_eq!(DType::from_numpy_code("u1"), Some(DType::U8));
        assert_eq!(DType::from_numpy_code("O8"), None);
        let v = DType::F32.le_slice_to_f32(&[0, 0, 128, 63, 0, 0, 0, 64]);
        assert_eq!(v, vec![1.0, 2.0]);
    }
}
