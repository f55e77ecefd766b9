//! Arm names: how an experiment names its target and an edge agent its arm.

/// The simulated arm's target name.
pub const SIM_TARGET: &str = "sim";

/// Checks an arm's name (an experiment's target, an agent's Hello): 1–64 characters of
/// `[A-Za-z0-9_-]`, and not `sim`.
pub fn check_arm_name(name: &str) -> Result<(), String> {
    if name == SIM_TARGET {
        return Err("\"sim\" is the simulated arm, not an arm's name".into());
    }
    if name.is_empty() || name.len() > 64 {
        return Err(format!("1 to 64 characters, got {}", name.len()));
    }
    if let Some(c) = name
        .chars()
        .find(|c| !(c.is_ascii_alphanumeric() || *c == '-' || *c == '_'))
    {
        return Err(format!("'{name}': '{c}' is not one of A-Z a-z 0-9 - _"));
    }
    Ok(())
}
