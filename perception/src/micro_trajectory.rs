//! The micro-trajectories of the hand-eye calibration (SPEC §6, thesis §4.3.2): small tip
//! displacements in the robot frame R whose OCT tip estimates and kinematic tips give `T_RO`
//! (`crate::handeye`).

use nalgebra::Vector3;

/// One step of a micro-trajectory (m): SPEC §6's 20 µm.
pub const STEP: f64 = 20e-6;

/// A micro-trajectory number other than 1 or 2.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("unknown micro-trajectory {0}: expected 1 or 2")]
pub struct UnknownTrajectory(pub u8);

/// Tip displacements (frame R, m) of micro-trajectory `which`, starting at zero. #1: 10 steps
/// along R.x, then R.z, then R.y; #2: that zigzag of 5 steps, twice. The steps along R.i go along
/// `signs[i]`·R.i (the caller picks the signs that move the tip away from the retina).
pub fn micro_trajectory(which: u8, signs: [f64; 3]) -> Result<Vec<Vector3<f64>>, UnknownTrajectory> {
    let (steps, repeats) = match which {
        1 => (10, 1),
        2 => (5, 2),
        other => return Err(UnknownTrajectory(other)),
    };
    let mut p = Vector3::zeros();
    let mut out = vec![p];
    for _ in 0..repeats {
        for axis in [0usize, 2, 1] {
            for _ in 0..steps {
                p[axis] += signs[axis] * STEP;
                out.push(p);
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_trajectories_step_along_x_z_y_and_come_to_their_ends() {
        let one = micro_trajectory(1, [1.0, -1.0, 1.0]).expect("#1");
        assert_eq!(one.len(), 31);
        assert!((one[30] - Vector3::new(10.0, -10.0, 10.0) * STEP).norm() < 1e-15);
        assert!((one[10] - Vector3::new(10.0, 0.0, 0.0) * STEP).norm() < 1e-15, "x first");
        assert!((one[20] - Vector3::new(10.0, 0.0, 10.0) * STEP).norm() < 1e-15, "then z");
        let two = micro_trajectory(2, [1.0; 3]).expect("#2");
        assert_eq!(two.len(), 31);
        assert!((two[15] - Vector3::repeat(5.0 * STEP)).norm() < 1e-15);
        assert!(one.windows(2).chain(two.windows(2)).all(|w| ((w[1] - w[0]).norm() - STEP).abs() < 1e-15));
        assert_eq!(micro_trajectory(3, [1.0; 3]), Err(UnknownTrajectory(3)));
    }
}
