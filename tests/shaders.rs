//! Every WGSL kernel parses and validates with naga, in both element-type preludes.

use stepp::gpu::Elem;
use stepp::gpu::shaders::{SHADERS, assemble, validate};

#[test]
fn every_shader_validates_in_f32_and_f16() {
    let combos = [
        (Elem::F32, Elem::F32),
        (Elem::F16, Elem::F16),
        (Elem::F16, Elem::F32),
    ];
    for (name, _) in SHADERS {
        for (s, o) in combos {
            let src = assemble(name, s, o).unwrap();
            if let Err(e) = validate(name, &src) {
                panic!("{name} ({s:?}/{o:?}) does not validate:\n{e}");
            }
        }
    }
}

#[test]
fn a_broken_shader_is_reported_with_its_name() {
    let err = validate("broken", "fn main() { let x: f32 = 1u; }").unwrap_err();
    let msg = err.to_string();
    assert!(msg.contains("broken"), "{msg}");
}
