//! Layout descriptors and the schema layout hash.
//!
//! Each message type lists its fields (name, type, offset, size) at compile time. The layout
//! hash is FNV-1a over every message's descriptor, so renaming, reordering, resizing or retyping
//! any field changes it. Processes compare hashes when they connect and in every header.

/// One field of a message as laid out in memory.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Field {
    pub name: &'static str,
    pub ty: &'static str,
    pub offset: usize,
    pub size: usize,
}

/// A message type's name, size, alignment and fields.
#[derive(Debug, Clone, Copy)]
pub struct MessageLayout {
    pub name: &'static str,
    pub size: usize,
    pub align: usize,
    pub fields: &'static [Field],
}

impl MessageLayout {
    /// True when the fields tile the struct exactly: no implicit padding anywhere, so the
    /// layout is the same for every compiler and language that follows the descriptor.
    pub const fn is_dense(&self) -> bool {
        let mut end = 0;
        let mut i = 0;
        while i < self.fields.len() {
            if self.fields[i].offset != end {
                return false;
            }
            end += self.fields[i].size;
            i += 1;
        }
        end == self.size
    }
}

/// The FNV-1a 64-bit offset basis: the hash of no bytes, where every [`fnv1a`] chain starts.
pub const FNV1A_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
/// The FNV-1a 64-bit prime.
pub const FNV1A_PRIME: u64 = 0x0000_0100_0000_01b3;

/// FNV-1a 64: folds `bytes` into the running hash `h` (start a chain from [`FNV1A_OFFSET`]).
/// The one FNV-1a of the project: the schema layout hash and the weights' observation layout
/// hash are both built from it.
pub const fn fnv1a(mut h: u64, bytes: &[u8]) -> u64 {
    let mut i = 0;
    while i < bytes.len() {
        h ^= bytes[i] as u64;
        h = h.wrapping_mul(FNV1A_PRIME);
        i += 1;
    }
    h
}

/// [`fnv1a`] over `v`'s eight little-endian bytes.
pub const fn fnv1a_u64(h: u64, v: u64) -> u64 {
    fnv1a(h, &v.to_le_bytes())
}

/// FNV-1a over a list of message layouts (names, sizes, alignments, every field).
pub const fn hash_layouts(layouts: &[MessageLayout]) -> u64 {
    let mut h = FNV1A_OFFSET;
    let mut m = 0;
    while m < layouts.len() {
        let l = &layouts[m];
        h = fnv1a(h, l.name.as_bytes());
        h = fnv1a_u64(h, l.size as u64);
        h = fnv1a_u64(h, l.align as u64);
        let mut f = 0;
        while f < l.fields.len() {
            let fd = &l.fields[f];
            h = fnv1a(h, fd.name.as_bytes());
            h = fnv1a(h, fd.ty.as_bytes());
            h = fnv1a_u64(h, fd.offset as u64);
            h = fnv1a_u64(h, fd.size as u64);
            f += 1;
        }
        m += 1;
    }
    h
}

/// The hash of every message in the schema, in a fixed order.
pub const SCHEMA_LAYOUT_HASH: u64 = hash_layouts(&crate::messages::ALL_LAYOUTS);

/// Defines a `#[repr(C)]` message struct together with its [`MessageLayout`] descriptor.
macro_rules! message {
    (
        $(#[$meta:meta])*
        pub struct $name:ident {
            $( $(#[$fmeta:meta])* pub $field:ident : $ty:ty ),* $(,)?
        }
    ) => {
        $(#[$meta])*
        #[repr(C)]
        #[derive(Debug, Clone, Copy, PartialEq)]
        #[cfg_attr(feature = "zero-copy", derive(iceoryx2_bb_derive_macros::ZeroCopySend))]
        pub struct $name {
            $( $(#[$fmeta])* pub $field: $ty ),*
        }

        impl $name {
            pub const LAYOUT: $crate::layout::MessageLayout = $crate::layout::MessageLayout {
                name: stringify!($name),
                size: core::mem::size_of::<$name>(),
                align: core::mem::align_of::<$name>(),
                fields: &[
                    $( $crate::layout::Field {
                        name: stringify!($field),
                        ty: stringify!($ty),
                        offset: core::mem::offset_of!($name, $field),
                        size: core::mem::size_of::<$ty>(),
                    } ),*
                ],
            };
        }
    };
}
pub(crate) use message;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::messages::*;

    #[test]
    fn fnv1a_matches_the_reference_vectors() {
        // 64-bit FNV-1a test vectors of the FNV reference implementation.
        assert_eq!(fnv1a(FNV1A_OFFSET, b""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(fnv1a(FNV1A_OFFSET, b"a"), 0xaf63_dc4c_8601_ec8c);
        assert_eq!(fnv1a(FNV1A_OFFSET, b"foobar"), 0x8594_4171_f739_67e8);
        // A chain is the hash of the concatenation.
        assert_eq!(
            fnv1a(fnv1a(FNV1A_OFFSET, b"foo"), b"bar"),
            fnv1a(FNV1A_OFFSET, b"foobar")
        );
        assert_eq!(
            fnv1a_u64(FNV1A_OFFSET, 7),
            fnv1a(FNV1A_OFFSET, &[7, 0, 0, 0, 0, 0, 0, 0])
        );
    }

    #[test]
    fn every_message_is_dense_and_8_aligned() {
        for l in ALL_LAYOUTS.iter() {
            assert!(l.is_dense(), "{} has implicit padding: {:?}", l.name, l.fields);
            assert_eq!(l.align, 8, "{}", l.name);
            assert_eq!(l.size % 8, 0, "{}", l.name);
        }
    }

    #[test]
    fn sizes_are_pinned() {
        // A change here is a wire change: bump SCHEMA_VERSION and update the pinned hash.
        assert_eq!(core::mem::size_of::<Header>(), 40);
        assert_eq!(core::mem::size_of::<LowState>(), 352);
        assert_eq!(core::mem::size_of::<LowCmd>(), 304);
        assert_eq!(core::mem::size_of::<OperatorCmd>(), 80);
        assert_eq!(core::mem::size_of::<SimTruth>(), 200);
        assert_eq!(core::mem::size_of::<Telemetry>(), 280);
    }

    #[test]
    fn layout_hash_is_pinned() {
        assert_eq!(
            SCHEMA_LAYOUT_HASH, PINNED_LAYOUT_HASH,
            "the schema layout changed: bump SCHEMA_VERSION and set PINNED_LAYOUT_HASH to {SCHEMA_LAYOUT_HASH:#018x}"
        );
    }

    const PINNED_LAYOUT_HASH: u64 = 0xb56c_573a_ae09_afcc;

    #[test]
    fn hash_sees_renames_reorders_and_retypes() {
        const A: &[Field] = &[
            Field {
                name: "a",
                ty: "f32",
                offset: 0,
                size: 4,
            },
            Field {
                name: "b",
                ty: "f32",
                offset: 4,
                size: 4,
            },
        ];
        const RENAMED: &[Field] = &[
            Field {
                name: "a",
                ty: "f32",
                offset: 0,
                size: 4,
            },
            Field {
                name: "c",
                ty: "f32",
                offset: 4,
                size: 4,
            },
        ];
        const RETYPED: &[Field] = &[
            Field {
                name: "a",
                ty: "f32",
                offset: 0,
                size: 4,
            },
            Field {
                name: "b",
                ty: "u32",
                offset: 4,
                size: 4,
            },
        ];
        const REORDERED: &[Field] = &[
            Field {
                name: "b",
                ty: "f32",
                offset: 0,
                size: 4,
            },
            Field {
                name: "a",
                ty: "f32",
                offset: 4,
                size: 4,
            },
        ];
        let h = |fields: &'static [Field]| {
            hash_layouts(&[MessageLayout {
                name: "M",
                size: 8,
                align: 4,
                fields,
            }])
        };
        let base = h(A);
        assert_eq!(base, h(A));
        assert_ne!(base, h(RENAMED));
        assert_ne!(base, h(RETYPED));
        assert_ne!(base, h(REORDERED));
    }
}
