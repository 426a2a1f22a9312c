// Independent reader of a 3D Tiles tileset (loaders.gl): prints a JSON summary to stdout.
// Usage: node read_tileset.mjs FOLDER/tileset.json
import { parse } from "@loaders.gl/core";
import fs from "node:fs";
import { Tiles3DLoader } from "@loaders.gl/3d-tiles";
import { Tileset3D } from "@loaders.gl/tiles";
import path from "node:path";

const file = path.resolve(process.argv[2]);
try {
  const json = await parse(fs.readFileSync(file), Tiles3DLoader,
                           { "3d-tiles": { isTileset: true } });
  const tileset = new Tileset3D(json, {});
  await tileset.tilesetInitializationPromise;
  const root = tileset.root;
  const contents = [];
  for (const tile of [root, ...root.children]) {
    const uri = path.resolve(path.dirname(file), tile.header.content.uri);
    const content = await parse(fs.readFileSync(uri), Tiles3DLoader,
                                { "3d-tiles": { isTileset: false, loadGLTF: true },
                                  gltf: { loadImages: false } });
    const meshes = content.gltf?.meshes ?? [];
    let vertices = 0;
    for (const m of meshes) for (const p of m.primitives) vertices += p.attributes.POSITION.value.length / 3;
    contents.push({ uri: tile.header.content.uri, type: content.type, vertices,
                    lodMetricValue: tile.lodMetricValue, refine: tile.refine });
  }
  console.log(JSON.stringify({
    version: json.asset.version, type: json.type, lodMetricType: json.lodMetricType,
    lodMetricValue: json.lodMetricValue,
    cartographicCenter: Array.from(tileset.cartographicCenter ?? []),
    cartesianCenter: Array.from(tileset.cartesianCenter ?? []),
    children: root.children.length, contents,
  }));
} catch (err) {
  console.error(`${file}: ${err?.stack ?? err}`);
  process.exit(3);
}
