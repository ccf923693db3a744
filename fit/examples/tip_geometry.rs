//! Where the template's fingertip keypoints sit (the tip convention, `pose::tip_geometry`):
//! per digit, the depth of MakeHuman's joint cube and of the tip centre under the skin's end
//! along the distal phalanx, and the local radius.
//!
//! `cargo run --release -p limbrig-fit --example tip_geometry`

#![allow(clippy::unwrap_used, clippy::print_stdout)]

fn main() {
    for side in [limbrig_template::Side::Right, limbrig_template::Side::Left] {
        let arm = limbrig_template::builtin(side).unwrap();
        let rig = limbrig_fit::pose::Rig::new(&arm).unwrap();
        let shape = arm.default_shape();
        println!("{side:?} (default shape)");
        for (f, g) in limbrig_fit::pose::tip_geometry(&arm, &rig, &shape)
            .iter()
            .enumerate()
        {
            let g = g.unwrap();
            println!(
                "  digit {f}: joint cube {:.1} mm inside the end, tip centre {:.1} mm inside, radius {:.1} mm, centre {:.1} mm from the cube",
                g.template_tip_depth * 1e3,
                g.centre_depth * 1e3,
                g.radius * 1e3,
                g.centre.distance(g.template_tip) * 1e3
            );
        }
    }
}
