"""Tiny robot models written inline as URDF strings."""

LINK = (
    '<link name="{name}"><inertial><mass value="1"/>'
    '<inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial></link>'
)


def _joint(name, kind, parent, child, xyz, axis, limits=True, rpy="0 0 0"):
    lim = (
        '<limit lower="-2.0" upper="2.0" effort="10" velocity="2.0"/>'
        if limits
        else ('<limit effort="10" velocity="2.0"/>')
    )
    if kind == "prismatic":
        lim = '<limit lower="-0.2" upper="0.3" effort="10" velocity="0.5"/>'
    return (
        f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
        f'<origin xyz="{xyz}" rpy="{rpy}"/><axis xyz="{axis}"/>{lim}</joint>'
    )


def robot(name, joints):
    links = {"base"} | {j[3] for j in joints}
    body = "".join(LINK.format(name=n) for n in sorted(links))
    body += "".join(_joint(*j) for j in joints)
    return f'<?xml version="1.0"?><robot name="{name}">{body}</robot>'


# A 6-DoF arm mixing revolute, continuous, prismatic joints and an unaligned axis, with a tool link.
MIXED = robot(
    "mixed",
    [
        ("j1", "revolute", "base", "l1", "0 0 0.1", "0 0 1"),
        ("j2", "revolute", "l1", "l2", "0 0 0.2", "0 1 0"),
        ("j3", "prismatic", "l2", "l3", "0 0 0.3", "0 0 1"),
        ("j4", "continuous", "l3", "l4", "0.05 0 0.1", "1 0 0", False),
        ("j5", "revolute", "l4", "l5", "0 0 0.1", "0 0.6 0.8"),
        ("j6", "continuous", "l5", "l6", "0 0 0.1", "0 0 1", False),
        ("tool_joint", "fixed", "l6", "tool", "0 0 0.05", "1 0 0"),
    ],
)

# A planar 3-link arm (revolute about z), reach 0.6 m.
PLANAR = robot(
    "planar",
    [
        ("a1", "revolute", "base", "p1", "0 0 0", "0 0 1"),
        ("a2", "revolute", "p1", "p2", "0.2 0 0", "0 0 1"),
        ("a3", "revolute", "p2", "p3", "0.2 0 0", "0 0 1"),
        ("tip_joint", "fixed", "p3", "tip", "0.2 0 0", "1 0 0"),
    ],
)

# One continuous joint only.
WHEEL = robot(
    "wheel",
    [
        ("spin", "continuous", "base", "w1", "0 0 0", "0 0 1", False),
        ("rim_joint", "fixed", "w1", "rim", "0.1 0 0", "1 0 0"),
    ],
)
