<?xml version="1.0" encoding="utf-8"?>
<!-- The sky of sky.xml under Mitsuba's path tracer over a glass sphere (a smooth dielectric), a
     mirror block (a smooth conductor) and a diffuse sphere: refraction, total internal reflection,
     reflections of reflections, and the light the sky sends through the glass onto the ground.
     No caustic of the point light: neither renderer's BSDF samples can find a point. -->
<scene version="3.0.0">
    <default name="spp" value="64"/>
    <default name="width" value="160"/>
    <default name="height" value="120"/>

    <integrator type="path">
        <integer name="max_depth" value="8"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="40"/>
        <transform name="to_world">
            <lookat origin="0, 2.2, 4.5" target="0, 0.4, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$width"/>
            <integer name="height" value="$height"/>
            <rfilter type="box"/>
        </film>
    </sensor>

    <emitter type="constant">
        <rgb name="radiance" value="0.8, 0.9, 1.1"/>
    </emitter>
    <emitter type="point">
        <point name="position" x="2" y="3" z="1.5"/>
        <rgb name="intensity" value="6, 5, 4"/>
    </emitter>

    <shape type="rectangle">
        <transform name="to_world">
            <scale value="2.5"/>
            <rotate x="1" angle="-90"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.6, 0.55, 0.5"/>
        </bsdf>
    </shape>
    <shape type="sphere">
        <point name="center" x="-0.6" y="0.5" z="0"/>
        <float name="radius" value="0.5"/>
        <bsdf type="dielectric">
            <float name="int_ior" value="1.5"/>
        </bsdf>
    </shape>
    <shape type="sphere">
        <point name="center" x="0.1" y="0.3" z="1.0"/>
        <float name="radius" value="0.3"/>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.2, 0.4, 0.7"/>
        </bsdf>
    </shape>
    <shape type="cube">
        <transform name="to_world">
            <scale value="0.35"/>
            <rotate y="1" angle="30"/>
            <translate x="0.7" y="0.35" z="0.2"/>
        </transform>
        <bsdf type="conductor">
            <rgb name="specular_reflectance" value="0.9, 0.85, 0.7"/>
        </bsdf>
    </shape>
</scene>
