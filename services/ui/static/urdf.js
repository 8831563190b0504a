// A small URDF reader for three.js: links, joints (revolute, continuous, prismatic, fixed),
// <mimic> joints and STL visuals. Enough for the UR5e + Robotiq 2F-85 the robot package ships.
import * as THREE from 'three';
import { STLLoader } from 'three/addons/STLLoader.js';

const stlCache = new Map();

function loadStl(url) {
  if (!stlCache.has(url)) {
    stlCache.set(url, new Promise((resolve, reject) => {
      new STLLoader().load(url, (geometry) => { geometry.computeVertexNormals(); resolve(geometry); }, undefined, reject);
    }));
  }
  return stlCache.get(url);
}

function numbers(text, fallback) {
  if (!text) return fallback;
  return text.trim().split(/\s+/).map(Number);
}

function originMatrix(element) {
  const origin = element ? element.querySelector(':scope > origin') : null;
  const xyz = numbers(origin?.getAttribute('xyz'), [0, 0, 0]);
  const rpy = numbers(origin?.getAttribute('rpy'), [0, 0, 0]);
  const m = new THREE.Matrix4();
  // URDF: R = Rz(yaw) * Ry(pitch) * Rx(roll), i.e. extrinsic XYZ.
  m.makeRotationFromEuler(new THREE.Euler(rpy[0], rpy[1], rpy[2], 'ZYX'));
  m.setPosition(xyz[0], xyz[1], xyz[2]);
  return m;
}

/**
 * Load a URDF: resolves to { root, joints, setJoints(values) }. `packageUrl` replaces
 * "package://"; `material` colours every visual.
 */
export async function loadUrdf(url, packageUrl, material) {
  const text = await (await fetch(url)).text();
  const doc = new DOMParser().parseFromString(text, 'application/xml');
  const robot = doc.querySelector('robot');
  const links = new Map();
  const loads = [];
  for (const linkEl of robot.querySelectorAll(':scope > link')) {
    const group = new THREE.Group();
    group.name = linkEl.getAttribute('name');
    for (const visual of linkEl.querySelectorAll(':scope > visual')) {
      const meshEl = visual.querySelector('geometry > mesh');
      if (!meshEl) continue;
      const file = meshEl.getAttribute('filename').replace('package://', packageUrl);
      const scale = numbers(meshEl.getAttribute('scale'), [1, 1, 1]);
      const holder = new THREE.Group();
      holder.applyMatrix4(originMatrix(visual));
      group.add(holder);
      loads.push(loadStl(file).then((geometry) => {
        const mesh = new THREE.Mesh(geometry, material);
        mesh.scale.set(scale[0], scale[1], scale[2]);
        holder.add(mesh);
      }));
    }
    links.set(group.name, group);
  }
  const joints = new Map();
  const children = new Set();
  for (const jointEl of robot.querySelectorAll(':scope > joint')) {
    const parent = links.get(jointEl.querySelector('parent').getAttribute('link'));
    const child = links.get(jointEl.querySelector('child').getAttribute('link'));
    const frame = new THREE.Group();
    frame.applyMatrix4(originMatrix(jointEl));
    const motion = new THREE.Group();
    frame.add(motion);
    motion.add(child);
    parent.add(frame);
    children.add(child.name);
    const mimicEl = jointEl.querySelector('mimic');
    joints.set(jointEl.getAttribute('name'), {
      type: jointEl.getAttribute('type'),
      axis: new THREE.Vector3(...numbers(jointEl.querySelector('axis')?.getAttribute('xyz'), [1, 0, 0])).normalize(),
      motion,
      mimic: mimicEl ? {
        joint: mimicEl.getAttribute('joint'),
        multiplier: Number(mimicEl.getAttribute('multiplier') ?? 1),
        offset: Number(mimicEl.getAttribute('offset') ?? 0),
      } : null,
      value: 0,
    });
  }
  const root = new THREE.Group();
  for (const [name, link] of links) if (!children.has(name)) root.add(link);
  await Promise.all(loads);

  function apply(joint, value) {
    joint.value = value;
    if (joint.type === 'revolute' || joint.type === 'continuous') {
      joint.motion.quaternion.setFromAxisAngle(joint.axis, value);
    } else if (joint.type === 'prismatic') {
      joint.motion.position.copy(joint.axis).multiplyScalar(value);
    }
  }

  function setJoints(values) {
    for (const [name, value] of Object.entries(values)) {
      const joint = joints.get(name);
      if (joint && !joint.mimic) apply(joint, value);
    }
    for (const joint of joints.values()) {
      if (joint.mimic) {
        const driver = joints.get(joint.mimic.joint);
        if (driver) apply(joint, driver.value * joint.mimic.multiplier + joint.mimic.offset);
      }
    }
  }

  return { root, joints, setJoints };
}
