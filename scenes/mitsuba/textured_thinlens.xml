<?xml version="1.0" encoding="utf-8"?>
<!-- Textures, a thin lens and three kinds of light, for Mitsuba 3 and jaxrt alike: the spot mesh
     (jaxrt/data/spot.obj, Keenan Crane, public domain) and a floor share a bitmap whose yellow
     corner shows any flip of u or v; a disk and a sphere; a point light, a disk light and a
     sphere light. Render with `jaxrt render scenes/mitsuba/textured_thinlens.xml`. -->
<scene version="3.0.0">
    <default name="spp" value="64"/>
    <default name="width" value="192"/>
    <default name="height" value="128"/>

    <integrator type="direct"/>

    <sensor type="thinlens">
        <float name="fov" value="45"/>
        <float name="aperture_radius" value="0.06"/>
        <float name="focus_distance" value="3.2"/>
        <transform name="to_world">
            <lookat origin="0.6, 1.5, 3.4" target="0, 0.35, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$width"/>
            <integer name="height" value="$height"/>
            <rfilter type="tent"/>
            <!-- filter the pixels at the border with samples beyond it, as jaxrt does -->
            <boolean name="sample_border" value="true"/>
        </film>
    </sensor>

    <texture type="bitmap" id="marks">
        <string name="filename" value="marked_checker.png"/>
    </texture>

    <shape type="rectangle">
        <transform name="to_world">
            <scale value="2"/>
            <rotate x="1" angle="-90"/>
        </transform>
        <bsdf type="diffuse">
            <ref name="reflectance" id="marks"/>
        </bsdf>
    </shape>
    <shape type="obj">
        <string name="filename" value="../../jaxrt/data/spot.obj"/>
        <transform name="to_world">
            <rotate y="1" angle="150"/>
            <scale value="0.6"/>
            <translate x="-0.1" y="0.44" z="0.1"/>
        </transform>
        <bsdf type="twosided">
            <bsdf type="diffuse">
                <ref name="reflectance" id="marks"/>
            </bsdf>
        </bsdf>
    </shape>
    <shape type="disk">
        <transform name="to_world">
            <scale value="0.35"/>
            <rotate y="1" angle="-35"/>
            <translate x="-1.0" y="0.4" z="-0.9"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.2, 0.5, 0.7"/>
        </bsdf>
    </shape>
    <shape type="sphere">
        <point name="center" x="0.85" y="0.25" z="0.35"/>
        <float name="radius" value="0.25"/>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.7, 0.3, 0.2"/>
        </bsdf>
    </shape>

    <emitter type="point">
        <point name="position" x="-1.2" y="2.2" z="1.6"/>
        <rgb name="intensity" value="5, 5, 4.5"/>
    </emitter>
    <shape type="disk">
        <transform name="to_world">
            <scale value="0.3"/>
            <rotate x="1" angle="120"/>
            <translate x="1.2" y="1.8" z="-0.6"/>
        </transform>
        <emitter type="area">
            <rgb name="radiance" value="6, 7, 9"/>
        </emitter>
    </shape>
    <shape type="sphere">
        <point name="center" x="-0.4" y="1.6" z="-1.2"/>
        <float name="radius" value="0.12"/>
        <emitter type="area">
            <rgb name="radiance" value="12, 8, 5"/>
        </emitter>
    </shape>
</scene>
